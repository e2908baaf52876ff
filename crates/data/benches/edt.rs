//! Euclidean distance transform of a 512 x 512 sparse-depth mask with 1000 measurements.

use criterion::{Criterion, criterion_group, criterion_main};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_chacha::rand_core::SeedableRng;

fn bench(c: &mut Criterion) {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let mut mask = vec![false; 512 * 512];
    for _ in 0..1000 {
        let i = rng.random_range(0..mask.len());
        mask[i] = true;
    }
    c.bench_function("edt_512x512_1000pts", |b| {
        b.iter(|| terramesh_data::distance_transform(std::hint::black_box(&mask), 512, 512).unwrap())
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
