from fusiond.cli import main

raise SystemExit(main())
