"""Recording and replay: what a run leaves behind and what reads it back.

`mcap_io` writes rosbag2-layout MCAP files (and recovers a cut one); `reader` is the one reader
of them (checked files with one-line errors, records, samples paired by stamp, the recorded
scenario) that plot, replay and runlog use; `recorder_node`
is the ROS recorder, a shell over `recorder` (the file it writes, ROS-free) and `recorded_topics`
(which topics, subscribed when); `offline_bag` writes the same file from an offline run; `runlog` turns a
recording into the paired samples of ``run.csv``; `runfiles` reads and writes the run directory
(run.csv, summary.json, scenario.yaml); `replay` republishes a log or re-runs the controller on it;
`plot` draws the report's figures from a run directory or an MCAP.
"""
