from orbitgrasp.cli import main

raise SystemExit(main())
