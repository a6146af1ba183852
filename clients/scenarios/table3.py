"""The paper's Table 3: the motion commands sent to arm1 and arm2, run twice (§6).

Poses as the paper writes them: (x, y, z) in mm and (roll, pitch, yaw) in degrees, in the
workspace frame W midway between the bases (tool-down convention, see ``cospace.robots.frames``).
"""

from __future__ import annotations

PoseMmDeg = tuple[float, float, float, float, float, float]

TABLE3: dict[str, tuple[tuple[str, PoseMmDeg], ...]] = {
    "arm1": (
        ("C11", (300.0, -250.0, 330.0, 0.0, 0.0, 0.0)),
        ("C12", (350.0, 0.0, 200.0, 0.0, 0.0, 0.0)),
        ("C13", (350.0, 51.0, 200.0, 0.0, 0.0, 0.0)),
        ("C14", (400.0, -250.0, 330.0, 0.0, 0.0, 0.0)),
    ),
    "arm2": (
        ("C21", (300.0, 250.0, 330.0, 0.0, 0.0, 0.0)),
        ("C22", (350.0, 0.0, 200.0, 0.0, 0.0, 0.0)),
        ("C23", (350.0, -51.0, 200.0, 0.0, 0.0, 0.0)),
        ("C24", (400.0, 250.0, 330.0, 0.0, 0.0, 0.0)),
    ),
}
"""Per arm, the labelled commands of one run of Table 3."""

REPEATS = 2
"""The paper runs the Table 3 commands twice."""


def table3_program(arm: str, repeats: int = REPEATS) -> list[tuple[str, PoseMmDeg]]:
    """Commands of ``arm`` for ``repeats`` runs of Table 3; labels get a prime per run (C11')."""
    out: list[tuple[str, PoseMmDeg]] = []
    for r in range(repeats):
        for label, pose in TABLE3[arm]:
            out.append((label + "'" * r, pose))
    return out
