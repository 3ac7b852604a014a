"""`python -m pwl.analysis`: the public command; the code is in `pwl.app.analysis`."""
from pwl.app.analysis import main

if __name__ == "__main__":
    raise SystemExit(main())
