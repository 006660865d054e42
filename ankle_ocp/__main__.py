from ankle_ocp.cli import main

raise SystemExit(main())
