"""controller_node: the ROS 2 shell (see node.py); the mathematics it runs is in :mod:`gimc_ros`."""


def main(argv=None) -> int:
    """The ``controller_node`` executable and ``python -m controller_node``: :func:`controller_node.node.main`,
    imported with a signal during the imports taken as a clean stop (:mod:`gimc_ros.ros.entry`)."""
    from gimc_ros.ros.entry import run

    return run("controller_node.node", "controller_node", argv)
