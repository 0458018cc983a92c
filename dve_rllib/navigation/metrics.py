"""Navigation metrics as SAVN computes them: success, SPL, and the "GreaterThan" buckets.

SAVN (``runners/train_util.py``: ``compute_spl``, ``get_bucketed_metrics``;
``main_eval.py`` averages each key over the episodes that report it):

- L, the shortest path length, counts *nodes*: ``len(nx.shortest_path(...))``
  to the nearest state from which a goal instance is visible, so a start
  that already sees the target has L = 1.
- P, the agent's path length, is the episode length: the number of actions
  taken, Done included (``player.eps_len``). An optimal agent makes L - 1
  moves and then Done, L actions, so SPL = 1.
- SPL = success * L / max(P, L). SAVN writes L / P for a success; a success
  always has P >= L, so the two agree.
- Buckets: "GreaterThan/1" and "GreaterThan/5" hold the episodes with
  L >= 1 and L >= 5 (SAVN's test is ``best_path_length >= i`` despite the
  name; its README labels them "SPL >= 1" and "SPL >= 5"). An episode
  whose target is unreachable (SAVN's L = inf; None here) falls in both,
  with success and SPL 0.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

BUCKETS = (1, 5)


def spl(success: bool, shortest_path_length: int | None, path_length: int) -> float:
    """Success weighted by path length: success * L / max(P, L) (0 if L is unknown)."""
    if not success or shortest_path_length is None or shortest_path_length <= 0:
        return 0.0
    return float(shortest_path_length) / float(max(path_length, shortest_path_length))


def in_bucket(shortest_path_length: int | None, threshold: int) -> bool:
    """SAVN's bucket test, L >= threshold (an unreachable target, None, is in every bucket)."""
    return shortest_path_length is None or shortest_path_length >= threshold


def bucket_name(threshold: int) -> str:
    return f"GreaterThan/{threshold}"


def episode_metrics(
    *,
    success: bool,
    shortest_path_length: int | None,
    path_length: int,
    total_reward: float,
    room_type: str | None = None,
) -> dict[str, Any]:
    """One episode's record: success, spl, total_reward, episode_length, L, and its room type."""
    return {
        "success": float(bool(success)),
        "spl": spl(success, shortest_path_length, path_length),
        "total_reward": float(total_reward),
        "episode_length": int(path_length),
        "shortest_path_length": shortest_path_length,
        "room_type": room_type,
    }


def record_of_final_info(info: Mapping[str, Any]) -> dict[str, Any]:
    """The episode record (:func:`episode_metrics`) of the info NavigationEnv gives at an episode's end."""
    return episode_metrics(
        success=bool(info["success"]),
        shortest_path_length=info["shortest_path_length"],
        path_length=int(info["path_length"]),
        total_reward=float(info["total_reward"]),
        room_type=info.get("room_type"),
    )


_MEANS = ("success", "spl", "total_reward", "episode_length")


def _means(records: list[Mapping[str, Any]], prefix: str, out: dict[str, float]) -> None:
    out[f"{prefix}episodes"] = float(len(records))
    if not records:
        return
    for key in _MEANS:
        out[f"{prefix}{key}"] = sum(float(r[key]) for r in records) / len(records)


def aggregate(
    episodes: Iterable[Mapping[str, Any]], buckets: Iterable[int] = BUCKETS
) -> dict[str, float]:
    """Means over episode records (as :func:`episode_metrics` makes them).

    Keys: "success", "spl", "total_reward", "episode_length" and "episodes"
    (the count) overall; the same under "<room_type>/" per room type; and
    "GreaterThan/<i>/success", ".../spl", ".../episodes" per bucket (SAVN's
    L >= i). A group without episodes reports only its count, 0.
    """
    records = [dict(e) for e in episodes]
    for record in records:
        if "spl" not in record:
            record["spl"] = spl(
                bool(record["success"]),
                record.get("shortest_path_length"),
                record["episode_length"],
            )
    out: dict[str, float] = {}
    _means(records, "", out)
    for room_type in dict.fromkeys(r.get("room_type") for r in records if r.get("room_type")):
        _means([r for r in records if r.get("room_type") == room_type], f"{room_type}/", out)
    for threshold in buckets:
        name = bucket_name(threshold)
        members = [r for r in records if in_bucket(r.get("shortest_path_length"), threshold)]
        out[f"{name}/episodes"] = float(len(members))
        if members:
            out[f"{name}/success"] = sum(float(r["success"]) for r in members) / len(members)
            out[f"{name}/spl"] = sum(float(r["spl"]) for r in members) / len(members)
    return out
