from equimanip.cli import main

raise SystemExit(main())
