//! navifleet-dataset (in progress)
