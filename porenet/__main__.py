"""``python -m porenet`` is the ``porenet`` command line."""

from porenet.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
