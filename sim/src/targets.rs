//! (being written: see the calibration issue)
