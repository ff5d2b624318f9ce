from labrig.ui.cli import main

raise SystemExit(main())
