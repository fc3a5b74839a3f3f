"""The sizes an input may declare (docs/cli.md, "Caps"): joints, markers and samples of trial
data, models and image indexes, checked as soon as a reader knows each count, before any array
is allocated or any fit runs, each refusal naming the cap. The lab passes tighter caps for what
browsers upload (app/lab/transfer.py)."""

from __future__ import annotations

from dataclasses import dataclass

from projkin.io.checks import Where


@dataclass(frozen=True)
class Caps:
    """Counts an input may have at most.

    Attributes:
        joints: joints of an arm (``n_joints``, the length of ``q``).
        markers: markers (``n_markers``).
        samples: samples of trial data or of an image index.
    """

    joints: int = 32
    markers: int = 256
    samples: int = 200_000

    def check(self, where: Where, what: str, count: int) -> None:
        """ValueError at ``where`` when ``count`` of ``what`` ("joints", "markers", "samples")
        exceeds its cap."""
        cap = getattr(self, what)
        if count > cap:
            raise where.error(f"{count} {what}, more than the cap of {cap} {what}")


#: The command line's caps: every projkin command reads its inputs with these.
CLI_CAPS = Caps()
