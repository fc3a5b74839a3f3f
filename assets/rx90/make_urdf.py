"""Regenerate ``assets/rx90/rx90.urdf`` from the RX90 DH table in ``projkin.sim.robot``.

Usage: ``python assets/rx90/make_urdf.py`` (tests check that the committed file is up to date).
"""

from pathlib import Path

from projkin.sim.dh import urdf_from_dh
from projkin.sim.robot import RX90_DH, RX90_Q_LOWER, RX90_Q_UPPER


def main() -> None:
    out = Path(__file__).with_name("rx90.urdf")
    out.write_text(urdf_from_dh("rx90", RX90_DH, RX90_Q_LOWER, RX90_Q_UPPER))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
