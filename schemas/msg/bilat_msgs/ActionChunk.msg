# A policy's answer to one observation: the predicted leader trajectory for the next `steps`
# periods. Key expression bilat/<robot_id>/action_chunk.

# stamp = the stamp of the observation this chunk answers (edge time) [s]; frame_id = robot id.
std_msgs/Header header
# seq and sent_wall_ns of that observation, echoed.
uint64 observation_seq
uint64 observation_sent_wall_ns
# Identity of the model that produced the chunk, e.g. "cup-hashed@3f2a9c1e" (checkpoint folder
# name and the first 8 hex digits of the SHA-256 of its weights).
string model_id
# Time between consecutive actions [s], e.g. 0.01: action i is the leader state at
# stamp + i * period_s (action 0 at the observation itself, the ACT convention).
float64 period_s
# Number of actions in the chunk.
uint32 steps
# Joint names, in robot-spec order; angle/velocity/torque are steps × joints, row-major by step.
string[] joint_names
# Predicted leader θ [rad].
float64[] angle
# Predicted leader θ̇ [rad/s].
float64[] velocity
# Predicted leader τ [N·m].
float64[] torque
# Time the observation waited at the brain before its forward pass started [s].
float64 queue_s
# Duration of the batched forward pass (including embedding lookup and (de)normalisation) [s].
float64 model_s
# Number of robots in that forward pass.
uint32 batch_size
