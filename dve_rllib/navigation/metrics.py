"""Navigation metrics as SAVN computes them: success, SPL and the "GreaterThan" buckets.

How SAVN counts L, P and the buckets is in docs/navigation.md ("SAVN's
rules, from SAVN's code").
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
