//! The vehicle's CAN/openpilot signals at a frame's time.
