"""ament_python shim: the metadata, dependencies and console scripts live in pyproject.toml.

This file only adds what a ROS 2 (colcon / ament_python) install needs besides the Python
package: the ament index marker, package.xml, the parameter and launch files, as data_files
relative to the install prefix. setup.cfg sends the console scripts to lib/gimc_ros/ for those
installs (where ``ros2 run gimc_ros <node>`` looks). ``pip install .`` keeps working unchanged.

What colcon and pip need that plain setuptools does not give (see docs/ros-interface.md):

* ``colcon build --symlink-install`` runs ``setup.py develop`` in build/gimc_ros/, where it
  symlinks setup.py, setup.cfg, the top-level packages and the data files, but not
  pyproject.toml: setuptools would find no metadata there and fail ("Multiple top-level packages
  discovered in a flat-layout"). :class:`_Distribution` then reads the pyproject.toml beside the
  real (symlink-resolved) setup.py.
* colcon-python-setup-py (0.2.9) reads the configured distribution through ``repr`` +
  ``ast.literal_eval``; setuptools stores pyproject's ``requires-python`` as a
  ``packaging.specifiers.SpecifierSet``, whose repr is not a literal, so colcon fails to identify
  the package. :class:`_Distribution` keeps it as the equivalent string.
* setuptools 65 (what a Python 3.11 venv brings) warns that ``[tool.setuptools]`` in
  pyproject.toml is "beta"; 68.1 (Jazzy's Ubuntu 24.04) no longer does: that one notice is
  silenced, so colcon's output shows only real warnings.
* ``pip install -e .``: see :meth:`_Distribution.has_data`.
"""
import os
import sys
import warnings
from glob import glob
from pathlib import Path

from setuptools import setup
from setuptools.dist import Distribution

PACKAGE = "gimc_ros"
# The source tree, also when colcon runs this file through a symlink in its build directory.
SOURCE = Path(__file__).resolve().parent

warnings.filterwarnings("ignore", message=r"Support for `\[tool\.setuptools\]` in `pyproject\.toml` is still \*beta\*")


class _Distribution(Distribution):
    def parse_config_files(self, filenames=None, ignore_option_errors=False):
        here = Path(self.src_root or os.curdir)
        if filenames is None and not (here / "pyproject.toml").exists() and (SOURCE / "pyproject.toml").is_file():
            # setup.cfg etc. as setuptools would find them, plus the source's pyproject.toml
            filenames = [*self.find_config_files(), str(SOURCE / "pyproject.toml")]
        super().parse_config_files(filenames, ignore_option_errors)
        for obj in (self, self.metadata):
            value = getattr(obj, "python_requires", None)
            if value is not None and not isinstance(value, str):
                obj.python_requires = str(value)

    def has_data(self):
        # setuptools' editable_wheel (`pip install -e .`; 65.5, 68.1 and 84.2 read alike) installs
        # the data files only if the distribution answers has_data(); distutils calls it
        # has_data_files(), so without this alias an editable install has no share/gimc_ros, no
        # ament marker and no lib/gimc_ros launchers
        return self.has_data_files()


def _files(pattern):
    # relative paths as install_data wants them; globbed in the source (colcon's build directory
    # holds symlinks to exactly these files)
    return sorted(glob(pattern, root_dir=SOURCE))


DATA = [
    ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
    (f"share/{PACKAGE}", ["package.xml"]),
    (f"share/{PACKAGE}/params", _files("params/*.yaml")),
    (f"share/{PACKAGE}/launch", _files("launch/*.py")),
]
# A wheel (pip install, also editable) puts the console scripts in <prefix>/bin; `ros2 run` looks
# in <prefix>/lib/gimc_ros: small launchers there exec the console scripts. colcon's setup.py
# install/develop already sends the scripts to lib/gimc_ros (setup.cfg), so they are not added.
if {"bdist_wheel", "editable_wheel"} & set(sys.argv):
    DATA.append((f"lib/{PACKAGE}", _files("resource/launchers/*")))

setup(distclass=_Distribution, data_files=DATA)
