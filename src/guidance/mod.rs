//! LaneNet guidance: binary lane mask and instance-embedding image for each frame.
