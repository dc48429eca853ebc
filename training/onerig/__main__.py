from onerig.cli import main

raise SystemExit(main())
