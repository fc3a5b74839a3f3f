"""``python -m projkin``: the same as the ``projkin`` console script."""

from projkin.entry import main

if __name__ == "__main__":
    raise SystemExit(main())
