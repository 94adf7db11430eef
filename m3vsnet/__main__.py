from m3vsnet.cli import main

raise SystemExit(main())
