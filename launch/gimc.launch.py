"""Both nodes with their params files: ``ros2 launch gimc_ros gimc.launch.py [namespace:=/rig2]
[mass_kg:=0.197] [delay_s:=0.0015] ...`` (pip users: ``gimc up``, the same without launch).

Fault arguments left empty keep the params file's value.
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

PACKAGE = "gimc_ros"
FAULTS = ("mass_kg", "delay_s", "noise_std_m", "force_disturbance_N", "sensor_gain", "sensor_bias_m",
          "coil_gain")


def _nodes(context):
    share = get_package_share_directory(PACKAGE)
    ns = LaunchConfiguration("namespace").perform(context)
    faults = {}
    for f in FAULTS:
        v = LaunchConfiguration(f).perform(context)
        if v != "":
            faults[f] = float(v)
    plant_params = [os.path.join(share, "params", "plant_sim.yaml"), faults]
    ctl_params = [os.path.join(share, "params", "controller.yaml")]
    return [
        Node(package=PACKAGE, executable="plant_sim_node", name="plant_sim", namespace=ns,
             parameters=plant_params, output="screen"),
        Node(package=PACKAGE, executable="controller_node", name="controller", namespace=ns,
             parameters=ctl_params, output="screen"),
    ]


def generate_launch_description():
    args = [DeclareLaunchArgument("namespace", default_value="", description="namespace of the rig, e.g. /rig2")]
    args += [DeclareLaunchArgument(f, default_value="", description=f"plant fault parameter {f} (empty: params file)")
             for f in FAULTS]
    return LaunchDescription([*args, OpaqueFunction(function=_nodes)])
