//! The 3D face model loader: never panics, every model it accepts writes back to the same bytes
//! and builds a finite mesh.
#![no_main]

use facetrace::face3d::{default_model, FaceModel3d};
use facetrace::pictures::mesh::{build, MeshOptions};
use facetrace::shape::Shape;
use glam::Vec2;
use libfuzzer_sys::fuzz_target;
use std::path::Path;
use std::sync::OnceLock;

/// A small valid file: the shipped model with its first two bases.
fn base() -> &'static [u8] {
    static B: OnceLock<Vec<u8>> = OnceLock::new();
    B.get_or_init(|| {
        let mut m = default_model();
        m.bases.truncate(2);
        m.variances.truncate(2);
        m.to_bytes().expect("the shipped model is valid")
    })
}

/// FNV-1a, the file's checksum.
fn fnv1a(bytes: &[u8]) -> u32 {
    bytes.iter().fold(0x811C_9DC5u32, |h, &b| {
        (h ^ b as u32).wrapping_mul(0x0100_0193)
    })
}

fuzz_target!(|data: &[u8]| {
    let (mut file, mode) = facetrace_fuzz::file_from(data, base());
    // Most edits would only meet the checksum: re-sign the file to reach the checks behind it.
    if mode & 2 != 0 && file.len() >= 4 {
        let n = file.len() - 4;
        let sum = fnv1a(&file[..n]);
        file[n..].copy_from_slice(&sum.to_le_bytes());
    }
    let Ok(model) = FaceModel3d::from_bytes_named(&file, Path::new("fuzz.ftb")) else {
        return;
    };
    assert_eq!(model.to_bytes().expect("a loaded model is valid"), file);
    let coeffs = vec![1.0; model.num_bases()];
    let s3 = model.shape(&coeffs);
    let s2 = Shape(std::array::from_fn(|i| {
        Vec2::new(i as f32, (i * i % 97) as f32)
    }));
    if let Ok(mesh) = build(&s3, &s2, (128, 128), &MeshOptions::default()) {
        assert!(mesh.positions.iter().all(|p| p.is_finite()));
        assert!(mesh.normals.iter().all(|p| p.is_finite()));
    }
});
