//! The ASM model loader: never panics, never allocates from an unchecked count, every model it
//! accepts writes back to the same bytes, and searching with it does not panic.
#![no_main]

use facetrace::gray::GrayImage;
use facetrace::landmarks::asm::{search, AsmModel, SearchOptions};
use glam::Vec2;
use libfuzzer_sys::fuzz_target;
use std::path::Path;
use std::sync::OnceLock;

/// Two small valid files: the shipped model cut down to one level and four shape modes, without
/// and with its first regression stage.
fn bases() -> &'static [Vec<u8>; 2] {
    static B: OnceLock<[Vec<u8>; 2]> = OnceLock::new();
    B.get_or_init(|| {
        let mut m = AsmModel::default_model();
        m.config.levels = 1;
        m.profiles.truncate(1);
        m.shape.modes.truncate(4);
        m.shape.eigenvalues.truncate(4);
        m.provenance = "fuzz".into();
        if let Some(c) = m.cascade.as_mut() {
            c.stages.truncate(1);
        }
        let with = m.to_bytes();
        m.cascade = None;
        [m.to_bytes(), with]
    })
}

fuzz_target!(|data: &[u8]| {
    let which = data.first().map_or(0, |m| (m >> 1) as usize % 2);
    let (file, mode) = facetrace_fuzz::file_from(data, &bases()[which]);
    let Ok(model) = AsmModel::from_bytes(&file, Path::new("fuzz.ftasm")) else {
        return;
    };
    assert_eq!(
        model.to_bytes(),
        file,
        "a loaded model writes back to its file"
    );
    // Searching costs milliseconds: only for some inputs, and not with big crops (legal, slow,
    // the same code).
    if mode & 4 == 0 || model.config.crop > 512 {
        return;
    }
    let mut img = GrayImage::new(96, 80);
    for (k, v) in img.data.iter_mut().enumerate() {
        *v = ((k * 31) % 256) as f32;
    }
    let init = model.shape_in_bbox(Vec2::new(20.0, 15.0), Vec2::new(70.0, 65.0));
    let paper = SearchOptions {
        max_iters_per_level: 2,
        ..SearchOptions::paper()
    };
    for opts in [SearchOptions::default(), paper] {
        let _ = search(&model, &img, &init, &opts);
    }
});
