"""``python -m t3vf_rl`` == ``t3vf-rl``."""

from t3vf_rl.cli.main import main

raise SystemExit(main())
