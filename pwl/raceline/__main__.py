from pwl.raceline.cli import main

raise SystemExit(main())
