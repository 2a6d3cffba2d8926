from aero_rt.cli import main

raise SystemExit(main())
