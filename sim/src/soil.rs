//! Soil: a terrain height profile along the cut in world coordinates, carved by the
//! bucket, and a seeded heterogeneous strength field below it; the cutting resistance
//! from the fundamental equation of earthmoving (FEE, eq 2.2 of the thesis; Reece 1964,
//! McKyes 1985, the form used by Luengo et al. 1998).
//!
//! FEE: `F = w (γ g d² N_γ + c d N_c + c_a d N_a + q d N_q)` for a blade of width `w`
//! cutting depth `d` at rake angle `α`, soil unit weight `γ g`, cohesion `c`, adhesion
//! `c_a`, surcharge `q`; the N factors follow from the failure-wedge geometry (McKyes
//! 1985, eq 4.9–4.12) with the failure angle β chosen to minimise the force (passive
//! failure). The strength field scales `c` and `c_a`: a softer topsoil over a stiffer
//! subsoil, a smooth and a rough lognormal component whose correlation lengths along the
//! cut (x) and with depth (z) set how *reactable* (smooth within a pass) and how
//! *predictable* (repeating between passes, which are at successive depths) the
//! disturbance is (section 5.3's terms), scattered rocks, and soil loosened under the
//! path of earlier passes.
//!
//! Sources of the default values (sandy clay loam): unit weight 17–19 kN/m³, friction
//! angle 25–35°, cohesion 5–15 kPa for a worked topsoil and 20–50 kPa for a compact,
//! dry subsoil (McKyes 1985 Table 2.1; Das, *Principles of Geotechnical Engineering*,
//! ch. 11–12; hard-setting Australian subsoils sit at the top of that range when dry);
//! soil–steel friction δ ≈ ½–⅔ φ and adhesion c_a ≈ ½ c (McKyes 1985 ch. 4). Chapter 6's
//! field at Marulan: topsoil about 40 cm over rocky subsoil (section 6.1). The Marulan
//! preset takes the dry, upper end (15 / 45 kPa): the thesis reports its machine
//! saturating in the first passes there (section 6.2.1). Its friction angle is the same
//! range's upper end too, 35° (a dry, compact, stony soil: McKyes 1985 Table 2.1, Das
//! ch. 12), with δ = 0.6 φ = 21° as before; at the range's middle (30°, δ 18°) the P
//! controller's record on the simulated machine falls short of Fig 6.4's (its pass 7
//! at 7.1 cm, under the 10 cm rough cut that the thesis's P never reached in 7 passes;
//! 11.8 cm at 35°, seeds 1–50, docs/simulation.md "Calibration targets").

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

use control_core::error::{ParamError, finite, non_negative, positive};
use control_core::metrics::point_segment_distance;

/// Standard gravity, m/s².
pub const GRAVITY_M_PER_S2: f64 = 9.81;

/// Parameters of a soil (all SI). Presets: [`SoilSpec::preset`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SoilSpec {
    pub name: String,
    /// Bulk density ρ of the bank soil, kg/m³.
    pub density_kg_per_m3: f64,
    /// Internal friction angle φ, rad.
    pub friction_angle_rad: f64,
    /// Soil–steel friction angle δ, rad.
    pub tool_friction_angle_rad: f64,
    /// Cohesion of the topsoil, Pa.
    pub topsoil_cohesion_pa: f64,
    /// Cohesion of the subsoil, Pa.
    pub subsoil_cohesion_pa: f64,
    /// Depth of the topsoil/subsoil transition below the original surface, m.
    pub topsoil_depth_m: f64,
    /// Adhesion as a fraction of cohesion, c_a / c.
    pub adhesion_ratio: f64,
    /// Standard deviation of log-cohesion of the smooth component.
    pub smooth_sigma: f64,
    /// Correlation lengths of the smooth component along the cut and with depth, m.
    /// Long along x: reactable; long in z: predictable.
    pub smooth_length_x_m: f64,
    pub smooth_length_z_m: f64,
    /// Standard deviation of log-cohesion of the rough component.
    pub rough_sigma: f64,
    /// Correlation lengths of the rough component, m.
    pub rough_length_x_m: f64,
    pub rough_length_z_m: f64,
    /// Rocks per m² of the vertical section.
    pub rocks_per_m2: f64,
    /// Largest rock diameter, m (section 6.1: up to 15 cm). Rocks are rigid and smaller
    /// than the bucket's mouth: one the tooth reaches is captured whole with the soil
    /// around it, one it never reaches is left behind (Assumption 3.1: "left behind or
    /// captured"; section 3.2.2: the bucket never became stuck). A rock is never cut
    /// through and adds no cutting strength; capturing one lifts it out of the ground
    /// and leaves its cavity.
    pub rock_diameter_max_m: f64,
    /// Depth below a pass's path that the pass loosens, m.
    pub loosened_depth_m: f64,
    /// Strength multiplier of loosened soil.
    pub loosened_factor: f64,
    /// Cohesion multiplier of soil that spilled back into the cut (pushed ahead of a
    /// full bucket and dropped when it left). That soil has been sheared through, and
    /// sheared soil keeps almost none of its cohesion (Jarzebowski et al. 1995, the
    /// finding the thesis's section 3.2.2 rests on): 0 by default, so that only its
    /// weight and friction resist the next pass (the FEE's γ and surcharge terms).
    #[serde(default)]
    pub spilled_cohesion_factor: f64,
    /// Swell: loose volume in the bucket per bank volume.
    pub swell_factor: f64,
}

/// The named soils.
pub const SOIL_PRESETS: [&str; 4] = ["marulan", "clay", "rocky", "homogeneous"];

impl SoilSpec {
    /// `marulan` (chapter 6's field, the default), `clay` (chapter 4's nearly homogeneous
    /// cohesive soil), `rocky`, and `homogeneous` (no variation at all: a control case).
    pub fn preset(name: &str) -> Option<Self> {
        let marulan = SoilSpec {
            name: "marulan".into(),
            density_kg_per_m3: 1800.0,
            // The dry upper end of sandy clay loam's 25–35°, δ = 0.6 φ (module doc).
            friction_angle_rad: 35f64.to_radians(),
            tool_friction_angle_rad: 21f64.to_radians(),
            topsoil_cohesion_pa: 15e3,
            subsoil_cohesion_pa: 45e3,
            topsoil_depth_m: 0.40,
            adhesion_ratio: 0.5,
            smooth_sigma: 0.25,
            smooth_length_x_m: 0.6,
            smooth_length_z_m: 0.3,
            rough_sigma: 0.25,
            rough_length_x_m: 0.05,
            rough_length_z_m: 0.05,
            rocks_per_m2: 2.0,
            rock_diameter_max_m: 0.15,
            loosened_depth_m: 0.08,
            loosened_factor: 0.6,
            spilled_cohesion_factor: 0.0,
            swell_factor: 1.25,
        };
        match name {
            "marulan" => Some(marulan),
            "clay" => Some(SoilSpec {
                name: "clay".into(),
                density_kg_per_m3: 1900.0,
                friction_angle_rad: 22f64.to_radians(),
                tool_friction_angle_rad: 14f64.to_radians(),
                topsoil_cohesion_pa: 15e3,
                subsoil_cohesion_pa: 25e3,
                topsoil_depth_m: 0.05,
                smooth_sigma: 0.1,
                smooth_length_x_m: 1.0,
                smooth_length_z_m: 0.6,
                rough_sigma: 0.08,
                rocks_per_m2: 0.3,
                rock_diameter_max_m: 0.08,
                ..marulan
            }),
            "rocky" => Some(SoilSpec {
                name: "rocky".into(),
                rocks_per_m2: 12.0,
                rough_sigma: 0.35,
                ..marulan
            }),
            "homogeneous" => Some(SoilSpec {
                name: "homogeneous".into(),
                topsoil_cohesion_pa: 20e3,
                subsoil_cohesion_pa: 20e3,
                smooth_sigma: 0.0,
                rough_sigma: 0.0,
                rocks_per_m2: 0.0,
                loosened_factor: 1.0,
                spilled_cohesion_factor: 1.0,
                ..marulan
            }),
            _ => None,
        }
    }

    pub fn validate(&self) -> Result<(), ParamError> {
        positive("density_kg_per_m3", self.density_kg_per_m3)?;
        positive("friction_angle_rad", self.friction_angle_rad)?;
        non_negative("tool_friction_angle_rad", self.tool_friction_angle_rad)?;
        if self.friction_angle_rad >= 60f64.to_radians() {
            return Err(ParamError::OutOfRange {
                name: "friction_angle_rad",
                value: self.friction_angle_rad,
                min: 0.0,
                max: 60f64.to_radians(),
            });
        }
        non_negative("topsoil_cohesion_pa", self.topsoil_cohesion_pa)?;
        non_negative("subsoil_cohesion_pa", self.subsoil_cohesion_pa)?;
        non_negative("topsoil_depth_m", self.topsoil_depth_m)?;
        non_negative("adhesion_ratio", self.adhesion_ratio)?;
        non_negative("smooth_sigma", self.smooth_sigma)?;
        non_negative("rough_sigma", self.rough_sigma)?;
        positive("smooth_length_x_m", self.smooth_length_x_m)?;
        positive("smooth_length_z_m", self.smooth_length_z_m)?;
        positive("rough_length_x_m", self.rough_length_x_m)?;
        positive("rough_length_z_m", self.rough_length_z_m)?;
        non_negative("rocks_per_m2", self.rocks_per_m2)?;
        non_negative("rock_diameter_max_m", self.rock_diameter_max_m)?;
        non_negative("loosened_depth_m", self.loosened_depth_m)?;
        positive("loosened_factor", self.loosened_factor)?;
        non_negative("spilled_cohesion_factor", self.spilled_cohesion_factor)?;
        positive("swell_factor", self.swell_factor)?;
        finite("density", self.density_kg_per_m3)?;
        Ok(())
    }
}

/// The blade the FEE is applied to.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CuttingTool {
    pub width_m: f64,
    /// Rake angle α, rad.
    pub rake_rad: f64,
    /// Surcharge q on the failure wedge (soil heaped ahead of a full bucket), Pa.
    pub surcharge_pa: f64,
    /// Deepest layer the tool engages at once, m.
    pub max_depth_m: f64,
}

/// Grid spacing of the strength field and of the terrain, m.
const FIELD_CELL_M: f64 = 0.02;
const TERRAIN_CELL_M: f64 = 0.01;
/// Depth covered by the strength field below the original surface, m.
const FIELD_DEPTH_M: f64 = 2.0;

/// FEE N factors tabulated over the rake angle.
#[derive(Debug, Clone, PartialEq)]
struct FeeTable {
    alpha_min_rad: f64,
    step_rad: f64,
    /// (N_γ, N_c, N_a, N_q) per angle.
    factors: Vec<[f64; 4]>,
}

impl FeeTable {
    /// McKyes (1985) N factors for a flat blade, minimised over the failure angle β.
    fn new(phi: f64, delta: f64) -> Self {
        let alpha_min_rad = 10f64.to_radians();
        let alpha_max_rad = 110f64.to_radians();
        let step_rad = 1f64.to_radians();
        let n = ((alpha_max_rad - alpha_min_rad) / step_rad).round() as usize + 1;
        let factors = (0..n)
            .map(|i| {
                let alpha = alpha_min_rad + i as f64 * step_rad;
                let mut best = [f64::INFINITY; 4];
                let mut best_total = f64::INFINITY;
                for k in 1..170 {
                    let beta = k as f64 * 0.5f64.to_radians();
                    let den = (alpha + delta).cos() + (alpha + delta).sin() / (beta + phi).tan();
                    if den <= 1e-6 || beta + phi >= std::f64::consts::PI {
                        continue;
                    }
                    let cot_a = 1.0 / alpha.tan();
                    let cot_b = 1.0 / beta.tan();
                    let cot_bp = 1.0 / (beta + phi).tan();
                    let n_gamma = (cot_a + cot_b) / (2.0 * den);
                    let n_c = (1.0 + cot_b * cot_bp) / den;
                    let n_a = (1.0 - cot_a * cot_bp) / den;
                    let n_q = (cot_a + cot_b) / den;
                    // Passive failure: the wedge that needs the least force for a
                    // representative mix of weight and cohesion.
                    let total = n_gamma + 4.0 * n_c + n_a;
                    if n_gamma > 0.0 && n_c > 0.0 && total < best_total {
                        best_total = total;
                        best = [n_gamma, n_c, n_a.max(0.0), n_q];
                    }
                }
                best
            })
            .collect();
        Self {
            alpha_min_rad,
            step_rad,
            factors,
        }
    }

    #[inline]
    fn lookup(&self, alpha_rad: f64) -> [f64; 4] {
        let last = self.factors.len() - 1;
        let pos = ((alpha_rad - self.alpha_min_rad) / self.step_rad).clamp(0.0, last as f64);
        let i = (pos as usize).min(last.saturating_sub(1));
        let t = pos - i as f64;
        let (a, b) = (self.factors[i], self.factors[(i + 1).min(last)]);
        [
            a[0] + t * (b[0] - a[0]),
            a[1] + t * (b[1] - a[1]),
            a[2] + t * (b[2] - a[2]),
            a[3] + t * (b[3] - a[3]),
        ]
    }
}

/// The ground along the trench: surface profile (carved), strength field, rocks,
/// loosening. World frame: x along the trench, y up, the original surface at
/// `surface_y_m`.
#[derive(Debug, Clone, PartialEq)]
pub struct Ground {
    spec: SoilSpec,
    x_min_m: f64,
    surface_y_m: f64,
    /// Current surface height per terrain column, m.
    height_m: Vec<f64>,
    /// Surface height before any digging, per column, m.
    original_m: Vec<f64>,
    /// Lowest y of the loosened soil in each column, m; +∞ where nothing is loosened.
    loosened_to_m: Vec<f64>,
    /// Lowest y of the soil that spilled back into each column, m; +∞ where none did.
    spilled_to_m: Vec<f64>,
    /// Strength multiplier of cohesion per field cell (x-major).
    strength: Vec<f64>,
    /// The rocks still in the ground, by world x of their centres.
    rocks: Vec<Rock>,
    /// Rocks captured by the bucket so far.
    rocks_captured: usize,
    field_nx: usize,
    field_nz: usize,
    fee: FeeTable,
}

/// A rock in the ground: a rigid disc in the vertical section (world frame).
#[derive(Debug, Clone, Copy, PartialEq)]
struct Rock {
    x_m: f64,
    y_m: f64,
    radius_m: f64,
}

/// Unit-variance Gaussian random field on an nx × nz grid with the given correlation
/// lengths (cells), by separable Gaussian smoothing of white noise.
fn gaussian_field(
    rng: &mut ChaCha8Rng,
    nx: usize,
    nz: usize,
    lx_cells: f64,
    lz_cells: f64,
) -> Vec<f64> {
    let normal = Normal::new(0.0, 1.0).expect("unit normal");
    let mut f: Vec<f64> = (0..nx * nz).map(|_| normal.sample(rng)).collect();
    // A Gaussian of standard deviation σ (cells) as three box blurs of radius r,
    // σ² ≈ 3 · ((2r + 1)² − 1) / 12 (the central-limit approximation): O(n) per pass
    // whatever the correlation length, with the edges replicated.
    let radius = |sigma: f64| -> usize {
        let width = (4.0 * sigma * sigma + 1.0).sqrt();
        (((width - 1.0) / 2.0).round().max(0.0)) as usize
    };
    let mut line = Vec::with_capacity(nx.max(nz));
    let mut scratch = Vec::with_capacity(nx.max(nz));
    let mut blur_axis = |data: &mut [f64], along_x: bool, r: usize| {
        if r == 0 {
            return;
        }
        let (lines, len) = if along_x { (nz, nx) } else { (nx, nz) };
        let index = |l: usize, k: usize| if along_x { k * nz + l } else { l * nz + k };
        for l in 0..lines {
            line.clear();
            line.extend((0..len).map(|k| data[index(l, k)]));
            for _ in 0..3 {
                box_blur(&line, &mut scratch, r);
                std::mem::swap(&mut line, &mut scratch);
            }
            for (k, v) in line.iter().enumerate() {
                data[index(l, k)] = *v;
            }
        }
    };
    blur_axis(&mut f, true, radius(lx_cells));
    blur_axis(&mut f, false, radius(lz_cells));
    let n = f.len() as f64;
    let mean = f.iter().sum::<f64>() / n;
    let sd = (f.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n)
        .sqrt()
        .max(1e-12);
    f.iter_mut().for_each(|v| *v = (*v - mean) / sd);
    f
}

/// One box blur of radius `r` over a line, edges replicated, into `out`.
fn box_blur(src: &[f64], out: &mut Vec<f64>, r: usize) {
    let n = src.len();
    out.clear();
    if n == 0 {
        return;
    }
    let at = |i: isize| src[i.clamp(0, n as isize - 1) as usize];
    let width = (2 * r + 1) as f64;
    let mut acc: f64 = (-(r as isize)..=r as isize).map(at).sum();
    for i in 0..n as isize {
        out.push(acc / width);
        acc += at(i + r as isize + 1) - at(i - r as isize);
    }
}

impl Ground {
    /// Flat ground at `surface_y_m` over world x ∈ [x_min, x_max], with the soil's
    /// strength field drawn from `seed`.
    pub fn new(
        spec: SoilSpec,
        surface_y_m: f64,
        x_min_m: f64,
        x_max_m: f64,
        seed: u64,
    ) -> Result<Self, ParamError> {
        spec.validate()?;
        finite("surface_y_m", surface_y_m)?;
        if x_max_m.partial_cmp(&x_min_m) != Some(std::cmp::Ordering::Greater) {
            return Err(ParamError::OutOfRange {
                name: "ground extent",
                value: x_max_m,
                min: x_min_m,
                max: f64::INFINITY,
            });
        }
        let columns = ((x_max_m - x_min_m) / TERRAIN_CELL_M).ceil() as usize + 1;
        let field_nx = ((x_max_m - x_min_m) / FIELD_CELL_M).ceil() as usize + 1;
        let field_nz = (FIELD_DEPTH_M / FIELD_CELL_M).ceil() as usize + 1;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let smooth = gaussian_field(
            &mut rng,
            field_nx,
            field_nz,
            spec.smooth_length_x_m / FIELD_CELL_M,
            spec.smooth_length_z_m / FIELD_CELL_M,
        );
        let rough = gaussian_field(
            &mut rng,
            field_nx,
            field_nz,
            spec.rough_length_x_m / FIELD_CELL_M,
            spec.rough_length_z_m / FIELD_CELL_M,
        );
        // The topsoil/subsoil boundary undulates ±5 cm along the cut.
        let boundary = gaussian_field(&mut rng, field_nx, 1, 1.0 / FIELD_CELL_M, 1.0);
        let mut strength = vec![1.0; field_nx * field_nz];
        for ix in 0..field_nx {
            let depth_boundary = spec.topsoil_depth_m + 0.05 * boundary[ix];
            for iz in 0..field_nz {
                let z = iz as f64 * FIELD_CELL_M;
                // Smooth (5 cm) transition from topsoil to subsoil cohesion.
                let s = 1.0 / (1.0 + (-(z - depth_boundary) / 0.025).exp());
                let layer = spec.topsoil_cohesion_pa
                    + s * (spec.subsoil_cohesion_pa - spec.topsoil_cohesion_pa);
                let i = ix * field_nz + iz;
                let log = spec.smooth_sigma * smooth[i] + spec.rough_sigma * rough[i];
                strength[i] = layer * log.exp();
            }
        }
        // Rocks: a Poisson number of discs in the section, uniform diameters.
        let area_m2 = (x_max_m - x_min_m) * FIELD_DEPTH_M;
        let mean_rocks = spec.rocks_per_m2 * area_m2;
        let rocks = if mean_rocks > 0.0 {
            rand_distr::Poisson::new(mean_rocks).map_or(0, |p| p.sample(&mut rng) as usize)
        } else {
            0
        };
        let mut rock_list = Vec::with_capacity(rocks);
        for _ in 0..rocks {
            let cx = rng.random_range(x_min_m..x_max_m);
            let cz = rng.random_range(0.0..FIELD_DEPTH_M);
            let r = 0.5
                * rng.random_range(
                    0.2 * spec.rock_diameter_max_m..=spec.rock_diameter_max_m.max(1e-6),
                );
            rock_list.push(Rock {
                x_m: cx,
                y_m: surface_y_m - cz,
                radius_m: r,
            });
        }
        rock_list.sort_by(|a, b| a.x_m.total_cmp(&b.x_m));
        let fee = FeeTable::new(spec.friction_angle_rad, spec.tool_friction_angle_rad);
        Ok(Self {
            spec,
            x_min_m,
            surface_y_m,
            height_m: vec![surface_y_m; columns],
            original_m: vec![surface_y_m; columns],
            loosened_to_m: vec![f64::INFINITY; columns],
            spilled_to_m: vec![f64::INFINITY; columns],
            strength,
            rocks: rock_list,
            rocks_captured: 0,
            field_nx,
            field_nz,
            fee,
        })
    }

    pub fn spec(&self) -> &SoilSpec {
        &self.spec
    }

    pub fn original_surface_y_m(&self) -> f64 {
        self.surface_y_m
    }

    #[inline]
    fn column(&self, x_m: f64) -> Option<usize> {
        let i = ((x_m - self.x_min_m) / TERRAIN_CELL_M).round();
        (i >= 0.0 && (i as usize) < self.height_m.len()).then_some(i as usize)
    }

    /// Surface height at world x, m (the original surface outside the modelled strip).
    #[inline]
    pub fn height_at(&self, x_m: f64) -> f64 {
        self.column(x_m)
            .map_or(self.surface_y_m, |i| self.height_m[i])
    }

    /// The terrain profile: (x, height) per column, m.
    pub fn profile(&self) -> impl Iterator<Item = (f64, f64)> + '_ {
        self.height_m
            .iter()
            .enumerate()
            .map(|(i, h)| (self.x_min_m + i as f64 * TERRAIN_CELL_M, *h))
    }

    /// Rocks the bucket has captured so far (each lifted out whole).
    pub fn rocks_captured(&self) -> usize {
        self.rocks_captured
    }

    /// Rocks still in the ground.
    pub fn rocks_left(&self) -> usize {
        self.rocks.len()
    }

    /// Cohesion at a point below the original surface, Pa (with loosening and spill).
    #[inline]
    pub fn cohesion_at(&self, x_m: f64, y_m: f64) -> f64 {
        let z = (self.surface_y_m - y_m).max(0.0);
        let ix = (((x_m - self.x_min_m) / FIELD_CELL_M).round().max(0.0) as usize)
            .min(self.field_nx - 1);
        let iz = ((z / FIELD_CELL_M).round() as usize).min(self.field_nz - 1);
        let mut c = self.strength[ix * self.field_nz + iz];
        if let Some(col) = self.column(x_m) {
            if y_m >= self.spilled_to_m[col] {
                c *= self.spec.spilled_cohesion_factor;
            } else if y_m >= self.loosened_to_m[col] {
                c *= self.spec.loosened_factor;
            }
        }
        c
    }

    /// Cutting resistance (N) on a tool whose tip is at (x, y), cutting a layer
    /// `depth_m` thick (the FEE's d: the thickness of soil the edge is removing,
    /// measured across its motion).
    #[inline]
    pub fn resistance_n(&self, x_m: f64, y_m: f64, depth_m: f64, tool: &CuttingTool) -> f64 {
        let CuttingTool {
            width_m,
            rake_rad,
            surcharge_pa,
            max_depth_m,
        } = *tool;
        // The bucket engages at most its own height of soil: below a deep surface (the
        // end wall of a trench) the failure wedge forms over the bucket face, not up to
        // the surface.
        let depth_m = depth_m.min(max_depth_m);
        if depth_m <= 0.0 {
            return 0.0;
        }
        let [n_g, n_c, n_a, n_q] = self.fee.lookup(rake_rad);
        let c = self.cohesion_at(x_m, y_m);
        let gamma = self.spec.density_kg_per_m3 * GRAVITY_M_PER_S2;
        width_m
            * (gamma * depth_m * depth_m * n_g
                + c * depth_m * n_c
                + self.spec.adhesion_ratio * c * depth_m * n_a
                + surcharge_pa * depth_m * n_q)
    }

    /// The tip moved from `from` to `to` (world x, y): lower the surface where the tip
    /// passed below it, loosen the soil under the path, and return the bank area
    /// removed, m² (per unit width).
    pub fn carve(&mut self, from: [f64; 2], to: [f64; 2]) -> f64 {
        // Clip the segment's columns to the modelled strip.
        if !(from[0].is_finite() && to[0].is_finite()) {
            return 0.0;
        }
        let last = (self.height_m.len() - 1) as f64;
        let (ra, rb) = (
            ((from[0] - self.x_min_m) / TERRAIN_CELL_M).round(),
            ((to[0] - self.x_min_m) / TERRAIN_CELL_M).round(),
        );
        if (ra < 0.0 && rb < 0.0) || (ra > last && rb > last) {
            return 0.0;
        }
        let (a, b) = (ra.clamp(0.0, last) as usize, rb.clamp(0.0, last) as usize);
        let (lo, hi) = (a.min(b), a.max(b));
        let mut removed = 0.0;
        for i in lo..=hi {
            let x = self.x_min_m + i as f64 * TERRAIN_CELL_M;
            // Tip height along the segment at this column (the end point if vertical).
            let y = if (to[0] - from[0]).abs() < 1e-12 {
                to[1].min(from[1])
            } else {
                let t = ((x - from[0]) / (to[0] - from[0])).clamp(0.0, 1.0);
                from[1] + t * (to[1] - from[1])
            };
            if y < self.height_m[i] {
                removed += (self.height_m[i] - y) * TERRAIN_CELL_M;
                self.height_m[i] = y;
                self.loosened_to_m[i] = self.loosened_to_m[i].min(y - self.spec.loosened_depth_m);
            }
        }
        removed + self.capture_rocks(from, to)
    }

    /// A rock the tooth's path `from` → `to` enters is captured: it is lifted out whole
    /// with the soil above its lower half (the ground drops to the rock's underside
    /// over its width), and that area is returned (m² per unit width) to go into the
    /// bucket. The tooth never cuts through a rock.
    fn capture_rocks(&mut self, from: [f64; 2], to: [f64; 2]) -> f64 {
        let (x_lo, x_hi) = (from[0].min(to[0]), from[0].max(to[0]));
        let reach = 0.5 * self.spec.rock_diameter_max_m;
        let first = self.rocks.partition_point(|r| r.x_m < x_lo - reach);
        let mut removed = 0.0;
        let mut i = first;
        while i < self.rocks.len() && self.rocks[i].x_m <= x_hi + reach {
            let rock = self.rocks[i];
            if point_segment_distance([rock.x_m, rock.y_m], from, to) > rock.radius_m {
                i += 1;
                continue;
            }
            self.rocks.remove(i);
            self.rocks_captured += 1;
            let (Some(lo), Some(hi)) = (
                self.column(rock.x_m - rock.radius_m),
                self.column(rock.x_m + rock.radius_m),
            ) else {
                continue;
            };
            for c in lo..=hi {
                let dx = self.x_min_m + c as f64 * TERRAIN_CELL_M - rock.x_m;
                let half = (rock.radius_m * rock.radius_m - dx * dx).max(0.0).sqrt();
                let underside = rock.y_m - half;
                if half > 0.0 && underside < self.height_m[c] {
                    removed += (self.height_m[c] - underside) * TERRAIN_CELL_M;
                    self.height_m[c] = underside;
                }
            }
        }
        removed
    }

    /// Spill `area_m2` (bank area per unit width) of loosened soil near world x: soil
    /// pushed ahead of a full bucket falls back into the cut, into its lowest part.
    /// Returns the area that did not fit below the original surface and spilled over
    /// the rim of the cut, m² (the planar model keeps no soil above the original ground).
    pub fn deposit(&mut self, x_m: f64, area_m2: f64) -> f64 {
        const SPREAD_M: f64 = 0.4;
        let (Some(lo), Some(hi)) = (self.column(x_m - SPREAD_M), self.column(x_m + SPREAD_M))
        else {
            return area_m2.max(0.0);
        };
        if area_m2 <= 0.0 || !area_m2.is_finite() {
            return 0.0;
        }
        // Loose soil runs down into the lowest ground within reach (the trench bottom):
        // fill the window up to the level L where the poured area equals `area_m2`.
        let window = &self.height_m[lo..=hi];
        let poured =
            |level: f64| window.iter().map(|h| (level - h).max(0.0)).sum::<f64>() * TERRAIN_CELL_M;
        let low = window.iter().fold(f64::INFINITY, |m, h| m.min(*h));
        let mut high = window.iter().fold(f64::NEG_INFINITY, |m, h| m.max(*h))
            + area_m2 / (window.len() as f64 * TERRAIN_CELL_M);
        let mut low = low;
        for _ in 0..60 {
            let mid = 0.5 * (low + high);
            if poured(mid) < area_m2 {
                low = mid;
            } else {
                high = mid;
            }
        }
        let level = (0.5 * (low + high)).min(self.surface_y_m);
        let placed = poured(level);
        for i in lo..=hi {
            let old = self.height_m[i];
            if level > old {
                self.height_m[i] = level;
                self.loosened_to_m[i] = self.loosened_to_m[i].min(old - self.spec.loosened_depth_m);
                self.spilled_to_m[i] = self.spilled_to_m[i].min(old);
            }
        }
        (area_m2 - placed).max(0.0)
    }

    /// Bank volume removed so far, m³, for a bucket of `width_m`.
    pub fn excavated_m3(&self, width_m: f64) -> f64 {
        self.height_m
            .iter()
            .zip(&self.original_m)
            .map(|(h, o)| (o - h).max(0.0) * TERRAIN_CELL_M)
            .sum::<f64>()
            * width_m
    }
}
