"""`python -m pwl.tracks`: the public command; the code is in `pwl.app.tracks`."""
from pwl.app.tracks import main

if __name__ == "__main__":
    raise SystemExit(main())
