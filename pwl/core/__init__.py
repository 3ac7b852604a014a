"""The foundation: interfaces, registry, planning geometry, track/map I/O, results I/O.

Nothing here imports `envs`, `agents`, `controllers`, `pwl.raceline` or `pwl.app` (an import-linter
contract in setup.cfg, run by the tests, keeps it so). Submodules are imported explicitly.
"""
