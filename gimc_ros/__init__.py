"""gimc-ros: Generalized Internal Model Control (GIMC) of a magnetic suspension, over ROS 2.

Layers, each importing only those below it: ``control`` (mathematics) <- ``sim`` (simulator,
closed loop) <- ``experiments`` (scenarios, studies) ; ``ros`` (the ROS 2 layer) <- ``cli`` and
``bench``. The nodes are the top-level packages ``plant_sim_node`` and ``controller_node``.

Reference: T. Namerikawa and H. Maruyama, "High Performance Robust Control of Magnetic
Suspension Systems Using GIMC Structure", ACC 2006. Equation numbers in docstrings refer to it.
"""

__version__ = "0.1.0"
