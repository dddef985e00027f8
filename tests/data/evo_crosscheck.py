# Cross-check for driftcast tests/formats.rs (path_length_and_final_yaw_agree_with_evo): planar
# path length and final yaw of the shipped TUM and KITTI pose slices, loaded with evo's readers.
# Run: python3 -m venv /tmp/evo-venv && /tmp/evo-venv/bin/pip install evo &&
#      /tmp/evo-venv/bin/python tests/data/evo_crosscheck.py tests/data
import math, sys
import numpy as np
import evo
from evo.tools import file_interface
from evo.core import transformations as tr

root = sys.argv[1]
print("evo", evo.__version__ if hasattr(evo, "__version__") else "?")

tum = file_interface.read_tum_trajectory_file(f"{root}/tum-freiburg1_xyz-groundtruth-head.txt")
xy = tum.positions_xyz[:, :2]
print("tum poses", tum.num_poses)
print("tum planar path length %.12f" % np.sum(np.linalg.norm(np.diff(xy, axis=0), axis=1)))
print("tum final yaw %.12f" % tr.euler_from_matrix(tum.poses_se3[-1], "sxyz")[2])
print("tum evo path_length (3D) %.12f" % tum.path_length)

kitti = file_interface.read_kitti_poses_file(f"{root}/kitti-poses-00-head.txt")
p = kitti.positions_xyz
planar = np.column_stack([p[:, 2], -p[:, 0]])  # X = t_z, Y = -t_x
print("kitti poses", kitti.num_poses)
print("kitti planar path length %.12f" % np.sum(np.linalg.norm(np.diff(planar, axis=0), axis=1)))
R = kitti.poses_se3[-1][:3, :3]
print("kitti final yaw %.12f" % math.atan2(-R[0, 2], R[2, 2]))
print("kitti evo path_length (3D) %.12f" % kitti.path_length)
