from ankle_ocp.app.cli import main

raise SystemExit(main())
