from gcs_guidance.shell.cli import main

raise SystemExit(main())
