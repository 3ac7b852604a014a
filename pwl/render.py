"""`python -m pwl.render`: the public command; the code is in `pwl.app.render`."""
from pwl.app.render import main

if __name__ == "__main__":
    raise SystemExit(main())
