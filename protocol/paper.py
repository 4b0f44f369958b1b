"""The paper's scenario (Chen, Ma, Dames, Sec. IV): the one place its numbers are declared.

The world simulates this scenario, and the robots' model assumes it unless
told otherwise, so both take their defaults from here. Each is a model
parameter a team can know before it enters (its robots' sensor, the
targets' top speed), never a fact about one run's ground truth.
"""

from __future__ import annotations

DT_S = 1.0  # length of one lock-step [s] (the paper's control period is not stated)
ROBOT_MAX_SPEED_MPS = 2.0  # v_max of the robots [m/s]
TARGET_MAX_SPEED_MPS = 1.5  # targets move at random velocities below this [m/s]
SENSOR_RANGE_M = 12.0  # isotropic sensor, field of view blocked by walls [m]
P_D = 0.8  # detection probability inside the field of view
NOISE_VAR_M2 = 0.25  # measurement covariance sigma^2 per axis in g(z | x) [m^2]
CLUTTER_RATE = 0.1  # expected false alarms per scan (present in the paper, rate not stated: a choice)
