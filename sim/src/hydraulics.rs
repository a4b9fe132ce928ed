//! Hydraulics (section 3.1, Appendix A Table A.2): one flow-control servo-valve
//! (Moog D633) and one double-acting cylinder per joint, all fed from a single supply of
//! two gear pumps charging a gas accumulator, limited by a relief valve.
//!
//! - Valve: spool position follows the ±10 mA command through a first-order lag; port
//!   flows obey the orifice law, `Q = C x_v sign(Δp) √|Δp|` (regularised near Δp = 0),
//!   supply → A / B → tank for x_v > 0 and the reverse for x_v < 0, so flow is
//!   proportional to command at constant pressure drop and falls with the square root of
//!   the drop as the load pressure rises (flow saturation, stall at supply pressure).
//! - Cylinder chambers: `V ṗ / β = Q − A ẋ ± leakage` with the effective bulk modulus of
//!   Table A.2 (100 MPa, hoses included) and the chamber plus hose dead volume; anti-
//!   cavitation and port relief valves bound the chamber pressures.
//! - Supply: `C(p) ṗ_s = Q_pump − Q_relief − Σ Q_valves`, the compliance being the lines
//!   (V/β) plus, above the 7 MPa pre-charge, the accumulator gas (polytropic). When the
//!   arm draws more than the pumps give the accumulator empties, pressure falls and every
//!   joint slows at once (flow coupling).
//!
//! The cylinders act on their joints through a constant moment arm each (torque =
//! arm × force): the thesis gives strokes but no linkage geometry, so each arm is the
//! stroke divided by the joint's travel (see [`CylinderSpec::pc05`]).

use serde::{Deserialize, Serialize};

use control_core::joint::{Joint, JointModel};

const LITRE_PER_MIN: f64 = 1e-3 / 60.0;

/// One cylinder and its mounting.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CylinderSpec {
    pub bore_m: f64,
    pub rod_m: f64,
    pub stroke_m: f64,
    /// Constant moment arm about the joint, m.
    pub moment_arm_m: f64,
    /// +1 if extending the cylinder increases the joint angle, −1 otherwise.
    pub direction: f64,
    /// Joint angle at mid-stroke, rad.
    pub mid_angle_rad: f64,
    /// Chamber dead volume plus hose volume per side, m³.
    pub dead_volume_m3: f64,
    /// Seal friction: Coulomb (N) and viscous (N·s/m). The viscous term lumps the
    /// laminar pressure losses of the hoses between valve and cylinder (Δp = R Q, so a
    /// force R A² ẋ on the piston), which are what damps the arm's hydraulic mode.
    pub coulomb_friction_n: f64,
    pub viscous_friction_n_s_per_m: f64,
    /// Piston leakage, m³/(s·Pa).
    pub leakage_m3_per_s_pa: f64,
}

impl CylinderSpec {
    /// Table A.1 cylinders. Moment arm = stroke / joint travel, with travels of 80°
    /// (boom), 110° (stick) and 185° (bucket, through its four-bar linkage), enough for
    /// the cut and the dump with margin on a PC05-class machine. Extending the boom cylinder raises the boom; extending the
    /// stick and bucket cylinders crowds the stick and curls the bucket (joint angles
    /// decreasing in our frame), so digging works on the head side, as on the machine.
    pub fn pc05(joint: Joint) -> Self {
        let (bore, stroke, travel_deg, direction, mid_deg) = match joint {
            Joint::Boom => (0.055, 0.354, 68.0, 1.0, 10.5),
            Joint::Stick => (0.050, 0.442, 110.0, -1.0, -85.0),
            Joint::Bucket => (0.050, 0.385, 185.0, -1.0, 295.0),
        };
        // Line resistance R = 2.5e10 Pa·s/m³ (hoses, manifold and valve passages): about
        // 4 MPa of loss at 10 l/min. This is the least known parameter of the model and
        // the one that damps the arm's hydraulic mode; it is chosen at the high end of
        // what retrofitted mobile machines show so that the free-motion identification
        // approaches Table 3.1's time constants and the gains of Table 4.1 are, as on the
        // thesis's machine, stable but close to the onset of oscillation (section 4.1).
        let hose_resistance_pa_s_per_m3 = 2.5e10;
        let head_area_m2 = std::f64::consts::PI / 4.0 * bore * bore;
        Self {
            bore_m: bore,
            rod_m: 0.030,
            stroke_m: stroke,
            moment_arm_m: stroke / f64::to_radians(travel_deg),
            direction,
            mid_angle_rad: f64::to_radians(mid_deg),
            dead_volume_m3: 0.05e-3,
            coulomb_friction_n: 400.0,
            viscous_friction_n_s_per_m: hose_resistance_pa_s_per_m3 * head_area_m2 * head_area_m2,
            leakage_m3_per_s_pa: 2e-14,
        }
    }

    pub fn head_area_m2(&self) -> f64 {
        std::f64::consts::PI / 4.0 * self.bore_m * self.bore_m
    }

    pub fn rod_area_m2(&self) -> f64 {
        self.head_area_m2() - std::f64::consts::PI / 4.0 * self.rod_m * self.rod_m
    }

    /// Cylinder extension (m, 0 … stroke) at a joint angle.
    #[inline]
    pub fn extension_m(&self, angle_rad: f64) -> f64 {
        0.5 * self.stroke_m + self.direction * self.moment_arm_m * (angle_rad - self.mid_angle_rad)
    }

    /// Joint angle at a cylinder extension.
    #[inline]
    pub fn angle_at(&self, extension_m: f64) -> f64 {
        self.mid_angle_rad
            + (extension_m - 0.5 * self.stroke_m) / (self.direction * self.moment_arm_m)
    }
}

/// A flow-control servo-valve.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ValveSpec {
    /// Flow coefficient at full spool, m³/(s·√Pa).
    pub flow_coefficient: f64,
    /// Spool first-order time constant, s (D633 small-signal response: phase −90° above
    /// 100 Hz, about 1.5 ms; full-stroke steps take ~12 ms, which the ±10 mA range and
    /// this lag reproduce closely enough at 100 Hz).
    pub spool_time_constant_s: f64,
    /// Pressure drop below which the orifice is treated as laminar, Pa.
    pub laminar_pa: f64,
    /// Command at full spool, mA.
    pub full_scale_ma: f64,
}

impl ValveSpec {
    /// A valve sized so that, unloaded, at half command and `supply_pa`, the joint moves
    /// at the thesis's free-motion gain (Table 3.1 K_v, i.e. K_v × 5 mA). The thesis does
    /// not give the valves' rated flows; this picks them from its own measurement (the
    /// result lies between the D633's 10 and 20 l/min sizes at 35 bar per land). Loaded
    /// motion then differs from eq (3.1) as physics says: gravity, soil, line losses and
    /// the supply pressure change the speed, which is the model error the thesis saw.
    pub fn sized_for(model: &JointModel, cylinder: &CylinderSpec, supply_pa: f64) -> Self {
        const SPOOL: f64 = 0.5;
        let v_m_per_s = model.kv_rad_per_s_per_ma * 10.0 * SPOOL * cylinder.moment_arm_m;
        let (a, b) = (cylinder.head_area_m2(), cylinder.rod_area_m2());
        // Unloaded steady extension against the line losses:
        // p_A A − p_B B = b_v v, A v = s C √(p_s − p_A), B v = s C √p_B
        // ⇒ s C = v √((A³ + B³) / (p_s A − b_v v)).
        let drive_n = (supply_pa * a - cylinder.viscous_friction_n_s_per_m * v_m_per_s)
            .max(0.1 * supply_pa * a);
        let c = v_m_per_s * ((a * a * a + b * b * b) / drive_n).sqrt() / SPOOL;
        Self {
            flow_coefficient: c,
            spool_time_constant_s: 0.0015,
            laminar_pa: 0.2e6,
            full_scale_ma: 10.0,
        }
    }

    /// Orifice flow for a pressure drop, m³/s at full opening (signed).
    #[inline]
    pub fn orifice(&self, dp_pa: f64) -> f64 {
        self.flow_coefficient * dp_pa / (dp_pa.abs() + self.laminar_pa).sqrt()
    }

    /// d(orifice)/d(Δp) at full opening, m³/(s·Pa) (≥ 0).
    #[inline]
    pub fn orifice_conductance(&self, dp_pa: f64) -> f64 {
        let a = dp_pa.abs();
        let s = a + self.laminar_pa;
        self.flow_coefficient * (0.5 * a + self.laminar_pa) / (s * s.sqrt())
    }
}

/// The shared supply.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SupplySpec {
    /// Two gear pumps, 11.9 l/min each at 2000 RPM (Table A.2).
    pub pump_flow_m3_per_s: f64,
    /// Relief valve setting, Pa (18.6 MPa) and the pressure rise at full pump flow.
    pub relief_pa: f64,
    pub relief_override_pa: f64,
    /// Accumulator pre-charge, Pa (7 MPa) and gas volume at pre-charge, m³.
    pub precharge_pa: f64,
    pub accumulator_volume_m3: f64,
    /// Polytropic exponent of the gas (1.4 adiabatic; fast cycling is near it).
    pub polytropic: f64,
    /// Oil volume of the supply lines, m³.
    pub line_volume_m3: f64,
    /// Effective bulk modulus of the oil, Pa (100 MPa, Table A.2).
    pub bulk_modulus_pa: f64,
    pub tank_pa: f64,
    /// Cross-port relief of the cylinder ports, Pa.
    pub port_relief_pa: f64,
}

impl Default for SupplySpec {
    fn default() -> Self {
        Self {
            pump_flow_m3_per_s: 2.0 * 11.9 * LITRE_PER_MIN,
            relief_pa: 18.6e6,
            relief_override_pa: 0.5e6,
            precharge_pa: 7.0e6,
            // A 0.75 l accumulator: the thesis gives the pre-charge, not the size; at
            // 18.6 MPa it holds about 0.4 l of oil, a second or two of peak demand.
            accumulator_volume_m3: 0.75e-3,
            polytropic: 1.4,
            line_volume_m3: 0.5e-3,
            bulk_modulus_pa: 100e6,
            tank_pa: 0.2e6,
            port_relief_pa: 21.0e6,
        }
    }
}

impl SupplySpec {
    /// Compliance of the supply node, m³/Pa.
    #[inline]
    pub fn compliance_m3_per_pa(&self, supply_pa: f64) -> f64 {
        let lines = self.line_volume_m3 / self.bulk_modulus_pa;
        if supply_pa > self.precharge_pa {
            let gas = self.accumulator_volume_m3
                * (self.precharge_pa / supply_pa).powf(1.0 / self.polytropic);
            lines + gas / (self.polytropic * supply_pa)
        } else {
            lines
        }
    }

    /// Flow through the relief valve, m³/s.
    #[inline]
    pub fn relief_flow(&self, supply_pa: f64) -> f64 {
        if supply_pa > self.relief_pa {
            self.pump_flow_m3_per_s * (supply_pa - self.relief_pa) / self.relief_override_pa
        } else {
            0.0
        }
    }
}

/// How fast each chamber's inflow falls as its pressure rises, and how fast the supply
/// draw rises with the supply pressure, m³/(s·Pa) — for the implicit pressure update.
#[inline]
pub fn valve_conductances(
    valve: &ValveSpec,
    spool: f64,
    supply_pa: f64,
    tank_pa: f64,
    pa: f64,
    pb: f64,
) -> (f64, f64, f64) {
    let s = spool.abs();
    if spool >= 0.0 {
        let ga = s * valve.orifice_conductance(supply_pa - pa);
        (ga, s * valve.orifice_conductance(pb - tank_pa), ga)
    } else {
        let gb = s * valve.orifice_conductance(supply_pa - pb);
        (s * valve.orifice_conductance(pa - tank_pa), gb, gb)
    }
}

/// Flows of one valve: into chamber A, into chamber B, and drawn from the supply, m³/s.
#[inline]
pub fn valve_flows(
    valve: &ValveSpec,
    spool: f64,
    supply_pa: f64,
    tank_pa: f64,
    pa: f64,
    pb: f64,
) -> (f64, f64, f64) {
    if spool >= 0.0 {
        let qa = spool * valve.orifice(supply_pa - pa);
        let qb = -spool * valve.orifice(pb - tank_pa);
        (qa, qb, qa)
    } else {
        let s = -spool;
        let qa = -s * valve.orifice(pa - tank_pa);
        let qb = s * valve.orifice(supply_pa - pb);
        (qa, qb, qb)
    }
}
