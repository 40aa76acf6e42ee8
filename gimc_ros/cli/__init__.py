"""The ``gimc`` command line: :func:`gimc_ros.cli.main.main`."""
