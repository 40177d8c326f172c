from ffsm.cli import main

raise SystemExit(main())
