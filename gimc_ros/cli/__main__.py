"""``python -m gimc_ros.cli``, the same as ``gimc``."""
from .main import main

raise SystemExit(main())
