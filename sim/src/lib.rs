//! navifleet-sim (in progress)
