from rtcore.cli.main import main

raise SystemExit(main())
