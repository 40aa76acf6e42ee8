"""``python -m controller_node``, the same as the ``controller_node`` executable."""
from .node import main

raise SystemExit(main())
