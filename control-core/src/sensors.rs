//! What the controller reads from the machine's sensors, and how: the 12-bit absolute
//! encoders of Table A.2 and their calibration (the angle at count zero per joint).
//! A real machine's calibration comes from its profile; the simulated excavator is
//! mounted with [`EncoderCalibration::default`].

use serde::{Deserialize, Serialize};

/// Encoder resolution: 12-bit absolute (Table A.2).
pub const ENCODER_COUNTS: u16 = 4096;
/// One encoder count, rad.
pub const ENCODER_RESOLUTION_RAD: f64 = 2.0 * std::f64::consts::PI / ENCODER_COUNTS as f64;

/// Encoder zero per joint (boom, stick, bucket): angle = offset + counts · resolution.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EncoderCalibration {
    /// The joint angle at count zero, rad.
    pub offset_rad: [f64; 3],
}

impl Default for EncoderCalibration {
    /// The PC05-7's encoders as mounted on the thesis's machine model: the working range
    /// of every joint falls inside one turn of counts.
    fn default() -> Self {
        Self {
            offset_rad: [-2.0, -3.5, 2.0],
        }
    }
}

impl EncoderCalibration {
    /// The angle the controller reads from encoder counts (the centre of the count).
    #[inline]
    pub fn angle_rad(&self, joint: usize, counts: u16) -> f64 {
        self.offset_rad[joint] + (counts as f64 + 0.5) * ENCODER_RESOLUTION_RAD
    }

    /// The counts an encoder reports at `angle_rad` (wrapping once a turn).
    #[inline]
    pub fn counts(&self, joint: usize, angle_rad: f64) -> u16 {
        let counts = ((angle_rad - self.offset_rad[joint]) / ENCODER_RESOLUTION_RAD).floor();
        (counts.rem_euclid(ENCODER_COUNTS as f64)) as u16
    }

    /// The three joint angles of a set of counts.
    #[inline]
    pub fn angles_rad(&self, counts: [u16; 3]) -> [f64; 3] {
        std::array::from_fn(|j| self.angle_rad(j, counts[j]))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counts_round_trip_to_the_centre_of_the_count() {
        let cal = EncoderCalibration::default();
        for j in 0..3 {
            for counts in [0u16, 1, 2047, 4095] {
                let angle = cal.angle_rad(j, counts);
                assert_eq!(cal.counts(j, angle), counts);
            }
            let a = cal.offset_rad[j] + 1.0;
            let back = cal.angle_rad(j, cal.counts(j, a));
            assert!((back - a).abs() <= 0.5 * ENCODER_RESOLUTION_RAD + 1e-12);
        }
    }
}
