# A lab's own reference path: a CSV with hip and knee columns in degrees over one gait
# cycle (uniformly spaced; a last row repeating the first is dropped). Set the file with
#   path.csv_file=/abs/path/to/path.csv   (relative paths are taken from the working dir)
name: csv
source: csv
csv_file: ???
hip_column: hip
knee_column: knee
points: 1000
# The rows must close: a gap of up to this many degrees (either joint) between the last
# row and the first is bridged; a larger one is refused, naming the file and the gap.
max_closing_gap_deg: 10.0
offset_deg: {hip: 0.0, knee: 0.0}
scale: {hip: 1.0, knee: 1.0}
