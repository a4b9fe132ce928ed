#![allow(clippy::unwrap_used)]
use control_core::analysis::*;
#[test]
fn explore() {
    for row in Table21Row::ALL {
        let mut v = vec![];
        for seed in 0..30 {
            let p = NoisyChannelParams { seed, ..row.params() };
            v.push(noisy_channel(&p).unwrap().attenuation);
        }
        let mn = v.iter().cloned().fold(f64::INFINITY, f64::min);
        let mx = v.iter().cloned().fold(0.0, f64::max);
        eprintln!("{:?} min {mn} max {mx}", row);
    }
}
