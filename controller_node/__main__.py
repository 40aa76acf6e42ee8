"""``python -m controller_node``, the same as the ``controller_node`` executable."""
from . import main

raise SystemExit(main())
