# A lab's own reference path: a CSV with hip and knee columns in degrees over one gait
# cycle (uniformly spaced; a last row repeating the first is dropped). Set the file with
#   path.csv_file=/abs/path/to/path.csv
# A relative name is looked for in the folder the command runs in, then in each
# --config-dir. A participant's first session journals the file found and its SHA-256;
# every later session uses that file, from any folder, and refuses it if it changed.
name: csv
source: csv
csv_file: ???
hip_column: hip
knee_column: knee
points: 1000
# The rows must close: a gap of up to this many degrees (either joint) between the last
# row and the first is bridged; a larger one is refused, naming the file and the gap.
max_closing_gap_deg: 10.0
# The angles must be plausible degrees: each joint spans at least this much over the
# cycle (a cycle in radians spans < 3), and none passes ±max_abs_angle_deg.
min_range_of_motion_deg: {hip: 5.0, knee: 5.0}
max_abs_angle_deg: 180.0
offset_deg: {hip: 0.0, knee: 0.0}
scale: {hip: 1.0, knee: 1.0}
