from etroll.cli import main

raise SystemExit(main())
