from pwl.raceline.optimizer import main

raise SystemExit(main())
