"""ament_python shim: the metadata, dependencies and console scripts live in pyproject.toml.

This file only adds what a ROS 2 (colcon / ament_python) install needs besides the Python
package: the ament index marker, package.xml and the parameter files, as data_files relative to
the install prefix. setup.cfg sends the console scripts to lib/gimc_ros/ for those installs
(where ``ros2 run gimc_ros <node>`` looks). ``pip install .`` keeps working unchanged.

colcon-python-setup-py (0.2.9) reads the configured distribution through ``repr`` +
``ast.literal_eval``; setuptools stores pyproject's ``requires-python`` as a
``packaging.specifiers.SpecifierSet``, whose repr is not a literal, so colcon fails to identify
the package. :class:`_Distribution` keeps it as the equivalent string (the pre-pyproject form).
"""
import sys
from glob import glob

from setuptools import setup
from setuptools.dist import Distribution

PACKAGE = "gimc_ros"


class _Distribution(Distribution):
    def parse_config_files(self, *args, **kwargs):
        super().parse_config_files(*args, **kwargs)
        for obj in (self, self.metadata):
            value = getattr(obj, "python_requires", None)
            if value is not None and not isinstance(value, str):
                obj.python_requires = str(value)


DATA = [
    ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
    (f"share/{PACKAGE}", ["package.xml"]),
    (f"share/{PACKAGE}/params", sorted(glob("params/*.yaml"))),
    (f"share/{PACKAGE}/launch", sorted(glob("launch/*.py"))),
]
# A wheel (pip install, also editable) puts the console scripts in <prefix>/bin; `ros2 run` looks
# in <prefix>/lib/gimc_ros: small launchers there exec the console scripts. colcon's setup.py
# install/develop already sends the scripts to lib/gimc_ros (setup.cfg), so they are not added.
if {"bdist_wheel", "editable_wheel"} & set(sys.argv):
    DATA.append((f"lib/{PACKAGE}", sorted(glob("resource/launchers/*"))))

setup(distclass=_Distribution, data_files=DATA)
