"""`python -m lmls` is the `lmls` command."""

from lmls.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
