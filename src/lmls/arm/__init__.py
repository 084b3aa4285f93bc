"""The arm stack every arm shares, real or simulated: the Robot and Camera protocols, inverse kinematics,
set-point motion and the safety filter, and the simulated Panda's MuJoCo scene."""
