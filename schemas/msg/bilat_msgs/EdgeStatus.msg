# State of an edge's autonomous controller (watchdog), published on every change and at 10 Hz.
# Key expression bilat/<robot_id>/status.

# stamp = edge time [s]; frame_id = robot id.
std_msgs/Header header
# "teleop", "autonomous" (following valid chunks) or "hold" (safe hold: no valid chunk covers now).
string mode
# Why the edge holds, e.g. "no chunk yet", "chunk stale (latest covers up to 1.230 s)", or empty.
string reason
# Chunks accepted and rejected (undecodable, wrong robot, wrong shape, NaN, out of limits) so far.
uint64 chunks_accepted
uint64 chunks_rejected
# Why the last chunk was rejected (empty if none was).
string last_rejection
# Round trip of the latest accepted chunk, observation put → chunk received, edge wall clock [s];
# NaN before the first.
float64 last_round_trip_s
# Simulation time spent in hold so far [s].
float64 hold_s
# Largest |commanded follower torque| / the joint's torque limit since the previous status
# (every joint; ≤ 1 by construction: the command is clamped).
float64 max_torque_ratio
