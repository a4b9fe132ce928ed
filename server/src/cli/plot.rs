//! Plots as SVG (plotters): the simulated Figure 6.4 of the thesis — mean d_xy RMS and
//! orientation RMS per pass for the five controllers, with the 10 cm rough-cut line.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{Context, anyhow};
use plotters::prelude::*;

use excavator_sim::experiments::ControllerCurves;

const COLOURS: [RGBColor; 5] = [
    RGBColor(0, 0, 0),
    RGBColor(120, 120, 120),
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
];

/// Figure 6.4 (a) d_xy and (b) θ RMS by pass.
pub fn figure_6_4(
    path: &Path,
    curves: &BTreeMap<String, ControllerCurves>,
    seeds: usize,
) -> anyhow::Result<()> {
    let root = SVGBackend::new(path, (1000, 420)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| anyhow!("{e}"))?;
    let panels = root.split_evenly((1, 2));
    let passes = curves
        .values()
        .map(|c| c.mean_dxy_rms_m_by_pass.len())
        .max()
        .unwrap_or(1);
    let order = ["p", "pi", "p-dob", "p-ilc", "p-dob-ilc"];
    for (panel, (title, pick)) in panels.iter().zip([
        ("(a) d_xy RMS (m)", 0usize),
        ("(b) bucket orientation RMS (rad)", 1usize),
    ]) {
        let series = |c: &ControllerCurves| -> Vec<f64> {
            if pick == 0 {
                c.mean_dxy_rms_m_by_pass.clone()
            } else {
                c.mean_theta_rms_rad_by_pass.clone()
            }
        };
        let top = curves
            .values()
            .flat_map(&series)
            .fold(0.0_f64, f64::max)
            .max(0.11)
            * 1.1;
        let mut chart = ChartBuilder::on(panel)
            .caption(format!("{title}, mean of {seeds} cuts"), ("sans-serif", 16))
            .margin(10)
            .x_label_area_size(35)
            .y_label_area_size(50)
            .build_cartesian_2d(0.5f64..passes as f64 + 0.5, 0.0f64..top)
            .map_err(|e| anyhow!("{e}"))?;
        chart
            .configure_mesh()
            .x_desc("pass")
            .x_labels(passes)
            .x_label_formatter(&|x| format!("{}", x.round() as i64))
            .draw()
            .map_err(|e| anyhow!("{e}"))?;
        if pick == 0 {
            chart
                .draw_series(LineSeries::new(
                    [(0.5, 0.10), (passes as f64 + 0.5, 0.10)],
                    BLACK.mix(0.3),
                ))
                .map_err(|e| anyhow!("{e}"))?
                .label("10 cm rough cut")
                .legend(|(x, y)| PathElement::new([(x, y), (x + 15, y)], BLACK.mix(0.3)));
        }
        for (i, name) in order.iter().enumerate() {
            let Some(c) = curves.get(*name) else { continue };
            let colour = COLOURS[i];
            let pts: Vec<(f64, f64)> = series(c)
                .iter()
                .enumerate()
                .map(|(p, v)| (p as f64 + 1.0, *v))
                .collect();
            chart
                .draw_series(LineSeries::new(pts.clone(), colour.stroke_width(2)))
                .map_err(|e| anyhow!("{e}"))?
                .label(*name)
                .legend(move |(x, y)| {
                    PathElement::new([(x, y), (x + 15, y)], colour.stroke_width(2))
                });
            chart
                .draw_series(pts.iter().map(|&p| Circle::new(p, 3, colour.filled())))
                .map_err(|e| anyhow!("{e}"))?;
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(|e| anyhow!("{e}"))?;
    }
    root.present()
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}
