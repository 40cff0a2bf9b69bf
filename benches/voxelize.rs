//! `cargo bench --bench voxelize`: the Rust voxeliser alone (the Python comparison against spconv
//! is `benches/voxelize.py`).
use criterion::{criterion_group, criterion_main, Criterion};
use riskmm_core::voxel::dynamic::{voxelize_dynamic, voxelize_dynamic_batch};
use riskmm_core::voxel::{voxelize, voxelize_batch, VoxelConfig};

fn cloud(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed | 1;
    let mut next = move || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        (s >> 11) as f32 / (1u64 << 53) as f32
    };
    (0..n)
        .flat_map(|_| {
            let r = 2.0 + 70.0 * next() * next();
            let a = next() * std::f32::consts::TAU;
            [r * a.cos(), r * a.sin(), next() * 4.0 - 3.0, next()]
        })
        .collect()
}

fn bench(c: &mut Criterion) {
    let cfg = VoxelConfig::new(
        [0.4, 0.4, 4.0],
        [-70.4, -40.0, -3.0, 70.4, 40.0, 1.0],
        32,
        32000,
    )
    .unwrap();
    let one = cloud(100_000, 1);
    c.bench_function("voxelize 100k points", |b| {
        b.iter(|| voxelize(&one, 4, &cfg).unwrap())
    });
    let clouds: Vec<Vec<f32>> = (0..20).map(|i| cloud(30_000, 10 + i)).collect();
    let refs: Vec<&[f32]> = clouds.iter().map(|c| c.as_slice()).collect();
    c.bench_function("voxelize_batch 20 x 30k points", |b| {
        b.iter(|| voxelize_batch(&refs, 4, &cfg).unwrap())
    });
    let dynamic = VoxelConfig::dynamic(cfg.voxel_size, cfg.pc_range).unwrap();
    c.bench_function("voxelize_dynamic 100k points", |b| {
        b.iter(|| voxelize_dynamic(&one, 4, &dynamic).unwrap())
    });
    c.bench_function("voxelize_dynamic_batch 20 x 30k points", |b| {
        b.iter(|| voxelize_dynamic_batch(&refs, 4, &dynamic).unwrap())
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
