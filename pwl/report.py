"""`python -m pwl.report`: the public command; the code is in `pwl.app.report`."""
from pwl.app.report import main

if __name__ == "__main__":
    raise SystemExit(main())
