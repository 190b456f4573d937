# Metadata of one Bi-LAT episode (a teleoperated demonstration or an autonomous trial).
# Written twice into each episode's MCAP on topic /episode/meta: once when the episode starts
# (finished = false, outcome fields empty or NaN) and once when it ends (finished = true).

# Version of the bilat_msgs schema the episode was written with (bilat_schemas::SCHEMA_VERSION).
string schema_version
# Task name, e.g. "cup_stacking" or "sponge_twisting".
string task
# Robot model, e.g. "open_manipulator_x" or "alpha".
string robot_model
# Robot (cell) id, the <robot_id> of the bilat/<robot_id>/... key expressions.
string robot_id
# Natural-language instruction of the episode, e.g. "softly grasp the cup".
string instruction
# How the leader references were produced: "teleop" (human or simulated operator),
# "autonomous" (policy action chunks) or "takeover" (the operator finishing from a state a
# policy reached).
string mode
# Seed of the simulation and of the simulated operator.
uint64 seed
# false in the copy written at episode start, true in the final copy written at the end.
bool finished

# Rate of the joint-state streams [Hz], e.g. 1000.
float64 joint_rate_hz
# Rate of the camera streams [Hz], e.g. 100.
float64 camera_rate_hz
# Camera names, in the order of the /camera/<name> topics, e.g. ["overhead", "side", "gripper"].
string[] camera_names
# Camera image size [px].
uint32 camera_width
uint32 camera_height

# Robot spec (arms, joints, limits, units) as JSON (serde_json of bilat_schemas::robot::RobotSpec).
string robot_spec_json
# Controller configuration (gains, cut-off frequencies) as JSON.
string controller_config_json

# Task stages, in order, e.g. ["pick", "move", "place"].
string[] stage_names
# Whether each stage was reached (same length as stage_names).
bool[] stage_reached
# Time from episode start at which each stage was reached [s]; NaN when not reached.
float64[] stage_time_s

# Whether the task succeeded (all stages reached).
bool success
# Episode duration [s].
float64 duration_s
# Time from episode start at which the gripper first closed on the object [s]; NaN when no grasp.
float64 grasp_start_s
# Time from episode start at which the gripper released the object [s]; NaN when no grasp.
float64 grasp_end_s
