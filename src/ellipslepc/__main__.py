from ellipslepc.cli import main

raise SystemExit(main())
