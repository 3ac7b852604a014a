"""`python -m pwl.run`: the public command; the code is in `pwl.app.run`."""
from pwl.app.run import main

if __name__ == "__main__":
    raise SystemExit(main())
