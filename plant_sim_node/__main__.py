"""``python -m plant_sim_node``, the same as the ``plant_sim_node`` executable."""
from . import main

raise SystemExit(main())
