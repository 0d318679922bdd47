//! The rig's LED array as the renderer sees it: LEDs fixed to the camera, modelled either as
//! distant lights (one direction and intensity each, the photometric-stereo idealisation) or as
//! near point sources with inverse-square falloff and an angular emission profile (what the
//! hardware really is).
//!
//! Everything is in the camera frame (OpenCV: x right, y down, z forward), millimetres.

use nalgebra::{Point3, Unit, Vector3};
use serde::{Deserialize, Serialize};
use std::f64::consts::{PI, TAU};

/// One LED.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Led {
    /// Position in the camera frame, mm.
    pub position: Point3<f64>,
    /// Principal emission direction (unit), camera frame.
    pub axis: Vector3<f64>,
    /// Relative intensity: irradiance at the object centre, on a surface facing the LED.
    pub intensity: f64,
}

/// How the LEDs illuminate a point.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum LightModel {
    /// Each LED is a direction (from the object centre toward the LED) and its intensity,
    /// the same everywhere on the object.
    Distant,
    /// Each LED is a point source: direction and distance per surface point, irradiance falling
    /// off as 1/r² (normalised to `intensity` at the object centre) and as `cos^profile_exponent`
    /// of the angle off the LED's axis.
    Near {
        /// Emission profile exponent (1 for a Lambertian emitter; larger is narrower).
        profile_exponent: f64,
    },
}

/// Light arriving at one surface point from one LED.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Incident {
    /// Unit direction from the point toward the light.
    pub direction: Unit<Vector3<f64>>,
    /// Irradiance on a surface facing the light.
    pub irradiance: f64,
    /// Distance to the light, mm (infinite for a distant light).
    pub distance: f64,
}

/// The LED array and its light model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LightRig {
    /// The LEDs, indexed as the controller indexes them.
    pub leds: Vec<Led>,
    /// How they illuminate.
    pub model: LightModel,
    /// The object's nominal centre in the camera frame, mm (what distant directions and
    /// intensities refer to).
    pub object_centre: Point3<f64>,
}

impl LightRig {
    /// `count` LEDs on rings around the camera–object axis, as on a dome fixed to the camera:
    /// each at `led_distance_mm` from the object centre (which is `object_distance_mm` in front of
    /// the camera), at polar angles up to `max_polar_deg` from the viewing axis, the rings
    /// holding more LEDs the wider they are. Intensities vary by a few percent, as real LEDs do.
    pub fn dome(
        count: usize,
        object_distance_mm: f64,
        led_distance_mm: f64,
        max_polar_deg: f64,
    ) -> Self {
        let object_centre = Point3::new(0.0, 0.0, object_distance_mm);
        let rings = ring_sizes(count);
        let mut leds = Vec::with_capacity(count);
        let ring_count = rings.len();
        for (ring, &size) in rings.iter().enumerate() {
            let polar = max_polar_deg.to_radians() * (ring + 1) as f64 / ring_count as f64;
            // Offset alternate rings by half a step so the directions interleave.
            let phase = if ring % 2 == 0 { 0.0 } else { PI / size as f64 };
            for k in 0..size {
                let azimuth = TAU * k as f64 / size as f64 + phase;
                // Toward the camera is −z; tilt away from it by the polar angle.
                let toward = Vector3::new(
                    polar.sin() * azimuth.cos(),
                    polar.sin() * azimuth.sin(),
                    -polar.cos(),
                );
                let position = object_centre + toward * led_distance_mm;
                let index = leds.len();
                leds.push(Led {
                    position,
                    axis: -toward,
                    intensity: 1.0 + 0.05 * ((index as f64 * 2.399).sin()),
                });
            }
        }
        Self {
            leds,
            model: LightModel::Distant,
            object_centre,
        }
    }

    /// The same LEDs with another light model.
    pub fn with_model(mut self, model: LightModel) -> Self {
        self.model = model;
        self
    }

    /// Direction from the object centre toward LED `led` (the distant-light direction).
    pub fn direction(&self, led: usize) -> Unit<Vector3<f64>> {
        Unit::new_normalize(self.leds[led].position - self.object_centre)
    }

    /// Light from LED `led` at `point` (camera frame).
    pub fn incident(&self, led: usize, point: &Point3<f64>) -> Incident {
        let source = &self.leds[led];
        match self.model {
            LightModel::Distant => Incident {
                direction: self.direction(led),
                irradiance: source.intensity,
                distance: f64::INFINITY,
            },
            LightModel::Near { profile_exponent } => {
                let offset = source.position - point;
                let distance = offset.norm();
                let direction = Unit::new_normalize(offset);
                let reference = (source.position - self.object_centre).norm();
                let off_axis_cos = (-direction.as_ref()).dot(&source.axis).max(0.0);
                Incident {
                    direction,
                    irradiance: source.intensity
                        * (reference / distance).powi(2)
                        * off_axis_cos.powf(profile_exponent),
                    distance,
                }
            }
        }
    }
}

/// Ring sizes summing to `count`, proportional to ring circumference (1, 2, 3, … parts).
fn ring_sizes(count: usize) -> Vec<usize> {
    let rings = match count {
        0..=8 => 1,
        9..=24 => 2,
        25..=48 => 3,
        49..=80 => 4,
        _ => 5,
    };
    let parts: usize = (1..=rings).sum();
    let mut sizes: Vec<usize> = (1..=rings).map(|r| count * r / parts).collect();
    let assigned: usize = sizes.iter().sum();
    if let Some(last) = sizes.last_mut() {
        *last += count - assigned;
    }
    sizes
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_dome_has_the_requested_leds_all_in_front_of_the_object_facing_it() {
        for count in [1, 12, 72, 96] {
            let rig = LightRig::dome(count, 600.0, 500.0, 50.0);
            assert_eq!(rig.leds.len(), count);
            for (i, led) in rig.leds.iter().enumerate() {
                // On the camera's side of the object, within 50° of the viewing axis.
                let d = rig.direction(i);
                assert!(d.z < -50f64.to_radians().cos() + 1e-9, "LED {i} at {d:?}");
                let to_centre = (rig.object_centre - led.position).normalize();
                assert!((to_centre - led.axis).norm() < 1e-12);
            }
        }
    }

    #[test]
    fn near_lights_fall_off_with_the_inverse_square_of_distance() {
        let rig = LightRig::dome(12, 600.0, 500.0, 40.0).with_model(LightModel::Near {
            profile_exponent: 0.0,
        });
        let led = rig.leds[3];
        let centre = rig.incident(3, &rig.object_centre);
        assert!((centre.irradiance - led.intensity).abs() < 1e-12);
        // Twice as far along the same ray from the LED: a quarter of the irradiance.
        let far = led.position + (rig.object_centre - led.position) * 2.0;
        let ratio = rig.incident(3, &far).irradiance / centre.irradiance;
        assert!((ratio - 0.25).abs() < 1e-12, "{ratio}");
    }

    #[test]
    fn the_emission_profile_dims_points_off_the_led_axis() {
        let rig = LightRig::dome(12, 600.0, 500.0, 40.0).with_model(LightModel::Near {
            profile_exponent: 2.0,
        });
        let led = rig.leds[0];
        let centre = rig.incident(0, &rig.object_centre).irradiance;
        // A point at the same distance but 30° off the LED's axis.
        let side = led.axis.cross(&Vector3::y()).normalize();
        let dir =
            (led.axis * 30f64.to_radians().cos() + side * 30f64.to_radians().sin()).normalize();
        let off_axis = led.position + dir * (rig.object_centre - led.position).norm();
        let dimmed = rig.incident(0, &off_axis).irradiance;
        assert!((dimmed / centre - 30f64.to_radians().cos().powi(2)).abs() < 1e-9);
    }
}
