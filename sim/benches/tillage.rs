//! Benchmark of the 1D tillage sweep of section 5.3 (`excavator tillage`): one field for
//! all five controllers × 10 iterations (the unit the CLI parallelises; the full sweep is
//! 4,112 of them), and the generation of one field. Run with
//! `cargo bench -p excavator-sim --bench tillage`.

use divan::{Bencher, black_box};
use excavator_sim::tillage::{FieldGrid, Sweep, TillageConfig};

fn main() {
    divan::main();
}

fn sweep() -> Sweep {
    Sweep::new(TillageConfig::thesis(), FieldGrid::thesis(), 1).expect("thesis sweep")
}

/// Fields at both ends and the middle of the grid (kernel sizes differ by 50×).
const FIELDS: [usize; 3] = [0, 2056, 4111];

/// One field, five controllers, ten iterations each (field generation included).
#[divan::bench(args = FIELDS)]
fn one_field_all_controllers(bencher: Bencher, index: usize) {
    let sweep = sweep();
    bencher.bench_local(|| sweep.run_field(black_box(index)).expect("field"));
}

/// Generating one stiction field from the shared noise sheet.
#[divan::bench(args = FIELDS)]
fn generate_field(bencher: Bencher, index: usize) {
    let sweep = sweep();
    bencher.bench_local(|| sweep.field(black_box(index)).expect("field"));
}
