"""gimc-ros: Generalized Internal Model Control (GIMC) of a magnetic suspension, over ROS 2.

The control mathematics (``plant``, ``simulator``, ``synthesis``, ``analysis``,
``factorization``, ``detector``, ``stepper``, ``scenarios``) is plain numpy/scipy/python-control
and imports nothing from ROS; the ROS 2 nodes live in ``gimc_ros.nodes``.

Reference: T. Namerikawa and H. Maruyama, "High Performance Robust Control of Magnetic
Suspension Systems Using GIMC Structure", ACC 2006.  Equation numbers in docstrings refer to it.
"""

__version__ = "0.1.0"
