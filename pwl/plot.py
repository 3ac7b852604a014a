"""`python -m pwl.plot`: the public command; the code is in `pwl.app.plot`."""
from pwl.app.plot import main

if __name__ == "__main__":
    raise SystemExit(main())
