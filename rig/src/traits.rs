//! The hardware seams the capture sequencer drives. Every rig backend implements these: the
//! native serial controller, a G-code turntable, the simulator.
//!
//! Methods take `&self` so one controller that drives both the turntable and the LEDs can be
//! shared (`Arc`) between the two roles; drivers serialise access internally.
//!
//! **Angle convention.** A turntable angle θ is in radians, measured from the index (home)
//! mark, positive in the direction of increasing motor steps, which on the rig is
//! counter-clockwise seen from above, i.e. a right-handed rotation about the world +Y axis
//! (up). `steps = round(θ / 2π · steps_per_rev)`. Calibration turns θ into the view pose.

use crate::error::HardwareError;
use async_trait::async_trait;
use std::f64::consts::TAU;
use std::time::Duration;

/// A motorised turntable.
#[async_trait]
pub trait Turntable: Send + Sync {
    /// Finds the index mark and defines angle 0 there; resolves when the motor has stopped.
    async fn home(&self) -> Result<(), HardwareError>;
    /// Turns to the absolute angle (radians, see the module's convention); resolves when the
    /// motor has stopped, with the angle reached (quantised to whole steps).
    async fn move_to(&self, angle_rad: f64) -> Result<f64, HardwareError>;
    /// The current angle, radians.
    async fn angle(&self) -> Result<f64, HardwareError>;
    /// Decelerates to a stop.
    async fn stop(&self) -> Result<(), HardwareError>;
    /// Stops at once and switches off what the device controls; the device must be homed again.
    async fn emergency_stop(&self) -> Result<(), HardwareError>;
    /// Motor steps per revolution: the angular resolution.
    fn steps_per_rev(&self) -> u32;
}

/// The photometric-stereo light array.
#[async_trait]
pub trait LightArray: Send + Sync {
    /// How many LEDs, indices `0..led_count`.
    fn led_count(&self) -> u16;
    /// Highest level.
    fn max_level(&self) -> u16;
    /// Sets one LED's level (0 = off); others keep theirs.
    async fn set_light(&self, led: u16, level: u16) -> Result<(), HardwareError>;
    /// Switches every LED off.
    async fn all_off(&self) -> Result<(), HardwareError>;
    /// Whether [`LightArray::strobe`] drives a camera trigger.
    fn supports_strobe(&self) -> bool {
        false
    }
    /// Lights one LED alone for `duration_us` and fires the camera trigger with it.
    async fn strobe(&self, led: u16, level: u16, duration_us: u32) -> Result<(), HardwareError> {
        let _ = (led, level, duration_us);
        Err(HardwareError::Unsupported {
            device: "this light array".into(),
            capability: "hardware-triggered strobes",
        })
    }
    /// How often the controller behind these lights was found restarted (it lost its state,
    /// so a frame captured while this changed must be retaken). Lights without a controller
    /// that can restart report 0.
    fn restarts(&self) -> u64 {
        0
    }
    /// Events that make the lighting of a frame exposed across them untrustworthy, counted
    /// since connecting: a fault (the controller darkens the rig), the safety cut-off, a
    /// restart, a lost link. The sequencer compares the count before and after each frame and
    /// retakes a frame it changed across. Lights that report no such events keep their
    /// [`restarts`](LightArray::restarts).
    fn disturbances(&self) -> Disturbances {
        let count = self.restarts();
        Disturbances {
            count,
            last: (count > 0).then(|| "the controller restarted".to_string()),
        }
    }
    /// How long the controller keeps LEDs lit without hearing from the host before it cuts
    /// them off (its safety timeout), if it has such a cut-off: the sequencer keeps the link
    /// alive well within it during long exposures ([`LightArray::keep_alive`]).
    fn host_silence_limit(&self) -> Option<Duration> {
        None
    }
    /// Which controller board this is, where it reports one (its serial number), so a scan
    /// resumed on another board is refused.
    fn identity(&self) -> Option<String> {
        None
    }
    /// Tells the controller the host is still there (a ping), without changing any LED.
    async fn keep_alive(&self) -> Result<(), HardwareError> {
        Ok(())
    }
}

/// The lighting-disturbing events of a [`LightArray`] so far (see
/// [`LightArray::disturbances`]).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Disturbances {
    /// How many since connecting.
    pub count: u64,
    /// What the last one was, for messages.
    pub last: Option<String>,
}

/// Radians to the nearest whole motor step.
pub fn angle_to_steps(angle_rad: f64, steps_per_rev: u32) -> i32 {
    (angle_rad / TAU * steps_per_rev as f64).round() as i32
}

/// Motor steps to radians.
pub fn steps_to_angle(steps: i32, steps_per_rev: u32) -> f64 {
    steps as f64 / steps_per_rev as f64 * TAU
}

/// Duration of a trapezoidal (or, for short moves, triangular) velocity profile.
pub(crate) fn trapezoid_duration(distance: f64, max_speed: f64, accel: f64) -> Duration {
    let ramp_distance = max_speed * max_speed / accel;
    let seconds = if distance >= ramp_distance {
        distance / max_speed + max_speed / accel
    } else {
        2.0 * (distance / accel).sqrt()
    };
    Duration::from_secs_f64(seconds.max(0.0))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn trapezoid_matches_hand_computed_profiles() {
        // 8000 steps at 4000 steps/s, 8000 steps/s²: 1.5 s cruise-equivalent + 0.5 s ramps.
        let t = trapezoid_duration(8000.0, 4000.0, 8000.0).as_secs_f64();
        assert!((t - 2.5).abs() < 1e-9, "{t}");
        // Too short to reach cruise speed: triangle, 2·sqrt(d/a).
        let t = trapezoid_duration(200.0, 4000.0, 8000.0).as_secs_f64();
        assert!((t - 2.0 * (200.0f64 / 8000.0).sqrt()).abs() < 1e-9, "{t}");
    }

    #[test]
    fn a_quarter_turn_is_a_quarter_of_the_steps() {
        assert_eq!(angle_to_steps(TAU / 4.0, 32_000), 8_000);
        assert_eq!(angle_to_steps(-TAU / 4.0, 32_000), -8_000);
        assert!((steps_to_angle(8_000, 32_000) - TAU / 4.0).abs() < 1e-12);
    }
}
