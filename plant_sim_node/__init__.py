"""plant_sim_node: the ROS 2 shell (see node.py); the mathematics it runs is in :mod:`gimc_ros`."""


def main(argv=None) -> int:
    """The ``plant_sim_node`` executable and ``python -m plant_sim_node``: :func:`plant_sim_node.node.main`,
    imported with a signal during the imports taken as a clean stop (:mod:`gimc_ros.ros.entry`)."""
    from gimc_ros.ros.entry import run

    return run("plant_sim_node.node", "plant_sim_node", argv)
