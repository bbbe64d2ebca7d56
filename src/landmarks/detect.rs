//! Face detection: the SeetaFace frontal detector (rustface, BSD-2, model shipped in `assets/`)
//! run on a downscaled copy of the frame, since it is slow on large images.

use crate::gray::GrayImage;
use crate::shape::Shape;
use glam::Vec2;

static SEETA_MODEL: &[u8] = include_bytes!("../../assets/seeta_fd_frontal_v1.0.bin");

/// Detection runs on a copy whose longer side is at most this many pixels.
const DETECT_MAX_SIDE: usize = 400;
/// Smallest face searched for, in pixels of the downscaled copy (rustface's minimum is 20).
const MIN_FACE: u32 = 24;
/// Size of the tracked face's landmark box in the verification crop, pixels.
const VERIFY_FACE_PX: u32 = 40;

/// A detected face: an axis-aligned box in frame pixels and the detector's score.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FaceBox {
    pub x: f32,
    pub y: f32,
    pub width: f32,
    pub height: f32,
    pub score: f32,
}

impl FaceBox {
    pub fn centre(&self) -> Vec2 {
        Vec2::new(self.x + 0.5 * self.width, self.y + 0.5 * self.height)
    }

    pub fn contains(&self, p: Vec2) -> bool {
        p.x >= self.x && p.y >= self.y && p.x <= self.x + self.width && p.y <= self.y + self.height
    }

    pub fn area(&self) -> f32 {
        self.width * self.height
    }
}

pub struct Detector {
    inner: Box<dyn rustface::Detector>,
}

impl Default for Detector {
    fn default() -> Self {
        Self::new()
    }
}

impl Detector {
    pub fn new() -> Detector {
        Detector::with_face_sizes(MIN_FACE, None)
    }

    /// A detector that only looks for faces between `min` and `max` pixels wide (in the image it
    /// is given, after the downscaling to DETECT_MAX_SIDE): fewer scales, faster.
    pub fn with_face_sizes(min: u32, max: Option<u32>) -> Detector {
        let model =
            rustface::read_model(SEETA_MODEL).expect("the embedded SeetaFace model is valid");
        let mut inner = rustface::create_detector_with_model(model);
        inner.set_min_face_size(min.max(20));
        if let Some(max) = max {
            inner.set_max_face_size(max);
        }
        inner.set_score_thresh(2.0);
        inner.set_pyramid_scale_factor(0.8);
        inner.set_slide_window_step(4, 4);
        Detector { inner }
    }

    /// All faces found, best score first. An image too small to hold a face gives none.
    pub fn detect(&mut self, img: &GrayImage) -> Vec<FaceBox> {
        if img.width < MIN_FACE as usize || img.height < MIN_FACE as usize {
            return Vec::new();
        }
        let longer = img.width.max(img.height);
        let scale = if longer > DETECT_MAX_SIDE {
            DETECT_MAX_SIDE as f32 / longer as f32
        } else {
            1.0
        };
        let small = if scale < 1.0 {
            let w = ((img.width as f32 * scale).round() as usize).max(1);
            let h = ((img.height as f32 * scale).round() as usize).max(1);
            img.resampled(Vec2::ZERO, scale, w, h)
        } else {
            img.clone()
        };
        let bytes = small.to_luma8();
        let data =
            rustface::ImageData::new(bytes.as_raw(), small.width as u32, small.height as u32);
        let mut faces: Vec<FaceBox> = self
            .inner
            .detect(&data)
            .into_iter()
            .map(|f| {
                let b = f.bbox();
                FaceBox {
                    x: b.x() as f32 / scale,
                    y: b.y() as f32 / scale,
                    width: b.width() as f32 / scale,
                    height: b.height() as f32 / scale,
                    score: f.score() as f32,
                }
            })
            .collect();
        faces.sort_by(|a, b| b.score.total_cmp(&a.score));
        faces
    }

    /// A detector for [`Detector::verify`]: faces near the crop's scale only.
    pub fn verifier() -> Detector {
        Detector::with_face_sizes(VERIFY_FACE_PX / 2, Some(VERIFY_FACE_PX * 2))
    }

    /// Looks for a face in a small crop around `s` (a tracked shape: is it still a face?); returns the box (frame pixels) if one
    /// holding the shape's centroid is found.
    pub fn verify(&mut self, img: &GrayImage, s: &Shape) -> Option<FaceBox> {
        let (min, max) = s.bbox();
        let size = (max - min).max_element();
        // The crop shows the face at about VERIFY_FACE_PX, inside a border of half its size.
        let scale = VERIFY_FACE_PX as f32 / size.max(1.0);
        let origin = min - Vec2::splat(0.5 * size);
        let side = ((2.0 * size * scale).ceil() as usize).max(24);
        let crop = img.resampled(origin, scale, side, side);
        let c = s.centroid();
        self.detect(&crop)
            .into_iter()
            .map(|b| FaceBox {
                x: b.x / scale + origin.x,
                y: b.y / scale + origin.y,
                width: b.width / scale,
                height: b.height / scale,
                score: b.score,
            })
            .find(|b| b.contains(c))
    }
}
