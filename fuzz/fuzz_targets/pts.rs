//! The 300-W `.pts` parser: never panics, and every shape it accepts writes and reads back.
#![no_main]

use facetrace::shape::{format_pts, parse_pts, Shape, N_POINTS};
use glam::Vec2;
use libfuzzer_sys::fuzz_target;
use std::path::Path;
use std::sync::OnceLock;

fn base() -> &'static [u8] {
    static B: OnceLock<Vec<u8>> = OnceLock::new();
    B.get_or_init(|| {
        let s = Shape(std::array::from_fn(|i| {
            Vec2::new(10.0 + i as f32 * 1.5, 200.0 - i as f32)
        }));
        format_pts(&s).into_bytes()
    })
}

fuzz_target!(|data: &[u8]| {
    let (file, _) = facetrace_fuzz::file_from(data, base());
    let text = String::from_utf8_lossy(&file);
    let Ok(s) = parse_pts(&text, Path::new("fuzz.pts")) else {
        return;
    };
    assert!(s.is_finite());
    let back =
        parse_pts(&format_pts(&s), Path::new("back.pts")).expect("a parsed shape reads back");
    for i in 0..N_POINTS {
        // Written with 3 decimals; f32 spacing near the 1e6 limit is 1/16.
        let tol = 1e-3 + 2e-7 * s[i].abs().max_element();
        assert!(
            (back[i] - s[i]).abs().max_element() <= tol,
            "{:?} -> {:?}",
            s[i],
            back[i]
        );
    }
});
