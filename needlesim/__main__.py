from needlesim.cli import main

raise SystemExit(main())
