# `bev-batch inspect` on files that are not complete recordings: exit code 1
# and the fragments. (A recording cut off in the middle is made by the test
# from a real run and checked the same way.)
01_empty.rrd: ["01_empty.rrd: the file is empty (0 bytes); expected a Rerun recording"]
02_text.rrd: ["02_text.rrd: not a readable Rerun recording"]
