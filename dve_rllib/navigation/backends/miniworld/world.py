"""MiniWorld, headless: EGL set-up and the world that renders a scene on SAVN's lattice.

``world(config)`` (one per process) builds a ``SceneSpec`` as MiniWorld
rooms and entities, places the agent on a lattice state, renders frames and
answers the visibility query; ``check_egl`` names the Debian packages EGL
needs. MiniWorld and pyglet are imported on the first scene built.
"""

from __future__ import annotations

import ctypes
import math
import sys
from collections.abc import Mapping
from typing import Any

import numpy as np

from dve_rllib.navigation.backends.miniworld.scenes import OBJECT_KINDS, RoomSpec, SceneSpec
from dve_rllib.navigation.lattice import GRID_SIZE, AgentState

__all__ = ["EGL_PACKAGES", "check_egl", "import_miniworld", "world"]

EGL_PACKAGES = ("libegl1", "libegl-mesa0", "libgl1-mesa-dri", "libglu1-mesa")
_VISIBILITY_HEIGHT = 96


def check_egl(library: str = "libEGL.so.1") -> None:
    """RuntimeError naming the Debian packages if the EGL library cannot be loaded."""
    try:
        ctypes.CDLL(library)
    except OSError as error:
        raise RuntimeError(
            f"MiniWorld renders headless through EGL, but {library!r} cannot be loaded ({error}); "
            f"install the Debian packages {', '.join(EGL_PACKAGES)} "
            f"(apt-get install {' '.join(EGL_PACKAGES)})"
        ) from None


def import_miniworld():
    """Import MiniWorld headless (EGL); idempotent."""
    # MiniWorld and pyglet are imported in functions: only once headless is set, on first use.
    import pyglet

    if not pyglet.options.get("headless") and "pyglet.window" in sys.modules:
        raise RuntimeError(
            "pyglet.window was imported before pyglet.options['headless'] = True; MiniWorld "
            "cannot render headless in this process (import this module before pyglet.window)"
        )
    # Must precede the first import of pyglet.window (miniworld imports it):
    # without it pyglet looks for an X display and fails with NoSuchDisplayException.
    pyglet.options["headless"] = True
    check_egl()
    import miniworld  # noqa: F401
    from miniworld import opengl

    if not getattr(opengl.Texture, "_dve_fast_load", False):
        opengl.Texture.load = classmethod(_load_texture)
        opengl.Texture._dve_fast_load = True
    return miniworld


def _load_texture(cls, tex_path):
    """MiniWorld's Texture.load, decoding with PIL instead of pyglet's slow converter."""
    import pyglet
    from PIL import Image
    from pyglet import gl

    with Image.open(tex_path) as image:
        # pyglet's rows run bottom-up; MiniWorld's texture coordinates expect that.
        rgba = image.convert("RGBA").transpose(Image.Transpose.FLIP_TOP_BOTTOM)
        width, height = rgba.size
        data = rgba.tobytes()
    tex = pyglet.image.ImageData(width, height, "RGBA", data, pitch=width * 4).get_texture()
    gl.glEnable(tex.target)
    gl.glBindTexture(tex.target, tex.id)
    gl.glTexImage2D(
        gl.GL_TEXTURE_2D, 0, gl.GL_RGB, width, height, 0, gl.GL_RGBA, gl.GL_UNSIGNED_BYTE, data
    )
    gl.glHint(gl.GL_GENERATE_MIPMAP_HINT, gl.GL_NICEST)
    gl.glGenerateMipmap(gl.GL_TEXTURE_2D)
    gl.glTexParameteri(gl.GL_TEXTURE_2D, gl.GL_TEXTURE_MAG_FILTER, gl.GL_LINEAR)
    gl.glTexParameteri(gl.GL_TEXTURE_2D, gl.GL_TEXTURE_MIN_FILTER, gl.GL_LINEAR_MIPMAP_LINEAR)
    gl.glBindTexture(gl.GL_TEXTURE_2D, 0)
    return tex


# One MiniWorld world per process: MiniWorld compiles every world's static
# geometry into display list 1 of a GL object space that all its windows
# share, so two live worlds would overwrite each other's walls.
_WORLD = None


def world(config: Mapping[str, Any]):
    """The process's renderer, rebuilt when the frame size changes."""
    global _WORLD
    size = (config["frame_width"], config["frame_height"])
    if _WORLD is None or _WORLD.frame_size != size:
        import_miniworld()
        if _WORLD is not None:
            _WORLD.close()
        _WORLD = _make_world_class()(*size)
    return _WORLD


def _make_world_class():
    from miniworld.entity import Box, MeshEnt
    from miniworld.miniworld import MiniWorldEnv
    from miniworld.opengl import FrameBuffer, drawBox
    from miniworld.params import DEFAULT_PARAMS
    from pyglet import gl

    params = DEFAULT_PARAMS.no_random()
    # MiniWorld's own stepping is unused, but its lattice-compatible steps
    # document the intent (0.25 m forward, 45 degree turns).
    params.set("forward_step", GRID_SIZE)
    params.set("turn_step", 45)

    class LatticeWorld(MiniWorldEnv):
        """A MiniWorldEnv whose world is a SceneSpec and whose agent sits on the lattice."""

        def __init__(self, width: int, height: int):
            self.frame_size = (width, height)
            self.spec = SceneSpec("empty", "kitchen", (RoomSpec(0.0, 2.0, 0.0, 2.0),))
            self.spec_objects: list[Any] = []
            super().__init__(
                obs_width=width, obs_height=height, window_width=8, window_height=8, params=params
            )
            vis_width = max(8, round(_VISIBILITY_HEIGHT * width / height))
            self.visibility_fb = FrameBuffer(vis_width, _VISIBILITY_HEIGHT, 1)

        def load(self, spec: SceneSpec, camera_height: float, field_of_view: float) -> None:
            if spec is not self.spec:
                self.spec = spec
                self.reset(seed=0)
            self.agent.cam_height = camera_height
            self.agent.cam_fov_y = field_of_view
            self.agent.cam_fwd_disp = 0.0

        def _gen_world(self):
            rooms = [
                self.add_rect_room(
                    min_x=r.min_x,
                    max_x=r.max_x,
                    min_z=r.min_z,
                    max_z=r.max_z,
                    wall_tex=r.wall_tex,
                    floor_tex=r.floor_tex,
                    ceil_tex=r.ceil_tex,
                )
                for r in self.spec.rooms
            ]
            for door in self.spec.doors:
                a, b = self.spec.rooms[door.a], self.spec.rooms[door.b]
                side_by_side_in_x = math.isclose(a.max_x, b.min_x) or math.isclose(b.max_x, a.min_x)
                if side_by_side_in_x:
                    self.connect_rooms(rooms[door.a], rooms[door.b], min_z=door.lo, max_z=door.hi)
                else:
                    self.connect_rooms(rooms[door.a], rooms[door.b], min_x=door.lo, max_x=door.hi)
            self.spec_objects = []
            for obj in self.spec.objects:
                kind = OBJECT_KINDS[obj.savn_class]
                if kind.entity == "box":
                    entity = Box(color=obj.color, size=kind.height)
                else:
                    entity = MeshEnt(kind.mesh.format(color=obj.color), kind.height, static=True)
                self.place_entity(entity, pos=np.array([obj.x, 0.0, obj.z]), dir=obj.dir)
                self.spec_objects.append(entity)
            first = self.spec.rooms[0]
            self.place_agent(pos=np.array([first.min_x, 0.0, first.min_z]), dir=0.0)

        def set_state(self, state: AgentState) -> None:
            self.agent.pos = np.array([state.x, 0.0, state.z])
            # SAVN heading 0 looks along +z; MiniWorld's dir 0 along +x and
            # its dir_vec is (cos d, 0, -sin d), so d = r - 90 degrees.
            self.agent.dir = math.radians(state.rotation - 90)
            # SAVN's horizon is positive looking down; MiniWorld's pitch positive up.
            self.agent.cam_pitch = -float(state.horizon)

        def frame(self) -> np.ndarray:
            return np.array(self.render_obs(), dtype=np.uint8, copy=True)

        def is_free(self, x: float, z: float, radius: float) -> bool:
            point = np.array([x, 0.0, z])
            if not any(room.point_inside(point) for room in self.rooms):
                return False
            return not self.intersect(self.agent, point, radius)

        def get_visible_ents(self):
            """MiniWorld's occlusion-query visibility, on each entity's own bounding box.

            docs/navigation.md ("MiniWorld") lists the differences from MiniWorld's.
            """
            entities = [e for e in self.entities if e is not self.agent]
            if not entities:
                return set()
            query_ids = (gl.GLuint * len(entities))()
            self.shadow_window.switch_to()
            fb = self.visibility_fb
            fb.bind()
            gl.glClearColor(*self.sky_color, 1.0)
            gl.glClearDepth(1.0)
            gl.glClear(gl.GL_COLOR_BUFFER_BIT | gl.GL_DEPTH_BUFFER_BIT)
            gl.glMatrixMode(gl.GL_PROJECTION)
            gl.glLoadIdentity()
            gl.gluPerspective(self.agent.cam_fov_y, fb.width / float(fb.height), 0.04, 100.0)
            gl.glMatrixMode(gl.GL_MODELVIEW)
            gl.glLoadIdentity()
            gl.gluLookAt(
                *self.agent.cam_pos, *(self.agent.cam_pos + self.agent.cam_dir), 0, 1.0, 0.0
            )
            gl.glDisable(gl.GL_TEXTURE_2D)
            for room in self.rooms:
                room._render()
            gl.glGenQueries(len(entities), query_ids)
            # Only the walls write depth: objects do not hide one another.
            gl.glDepthMask(gl.GL_FALSE)
            for index, ent in enumerate(entities):
                half = ent.radius / math.sqrt(2.0)
                x, y, z = ent.pos
                gl.glBeginQuery(gl.GL_ANY_SAMPLES_PASSED, query_ids[index])
                drawBox(
                    x_min=x - half,
                    x_max=x + half,
                    y_min=y,
                    y_max=y + ent.height,
                    z_min=z - half,
                    z_max=z + half,
                )
                gl.glEndQuery(gl.GL_ANY_SAMPLES_PASSED)
            gl.glDepthMask(gl.GL_TRUE)
            visible = set()
            for index, ent in enumerate(entities):
                result = (gl.GLuint * 1)(0)
                gl.glGetQueryObjectuiv(query_ids[index], gl.GL_QUERY_RESULT, result)
                if result[0]:
                    visible.add(ent)
            gl.glDeleteQueries(len(entities), query_ids)
            gl.glBindFramebuffer(gl.GL_FRAMEBUFFER, 0)
            return visible

        def close(self):
            super().close()
            self.shadow_window.close()

    return LatticeWorld
