# What a robot's edge sends the brain at the camera rate (100 Hz) in autonomous mode: the
# follower's state and every camera image at one instant, and the instruction in force.
# Key expression bilat/<robot_id>/observation.

# stamp = edge time of the observation (simulation time from the trial start) [s];
# frame_id = robot id.
std_msgs/Header header
# Counter of this edge's observations, from 0 at the trial start.
uint64 seq
# Wall clock of the edge when the observation was put on the network [ns since the Unix epoch];
# echoed back in the action chunk so the edge can time the round trip with its own clock.
uint64 sent_wall_ns
# The natural-language instruction, e.g. "strongly grasp the cup" (it may change between
# observations; the brain embeds whatever text it gets).
string instruction
# Robot model, e.g. "open_manipulator_x" (must match the policy's robot spec).
string robot_model
# Follower θ [rad], θ̇ [rad/s], τ [N·m] of every joint, in robot-spec joint order.
sensor_msgs/JointState follower
# One image per camera, in robot-spec camera order (frame_id = camera name).
sensor_msgs/Image[] images
