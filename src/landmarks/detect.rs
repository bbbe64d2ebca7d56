//! Face detection: the SeetaFace frontal detector (rustface, BSD-2, model shipped in `assets/`).
//!
//! A full-frame search is where the time goes (a lost face must come back at once, and a live
//! frame has 33 ms in all), so it runs coarse: on a copy at most `FRAME_SIDE` pixels long, with
//! a sparse scale pyramid (SeetaFace's last stages regress the box, so its size is not
//! quantised to the pyramid's steps). The ASM's box placement is trained on these boxes.

use crate::gray::GrayImage;
use crate::shape::Shape;
use glam::Vec2;
use std::sync::OnceLock;

static SEETA_MODEL: &[u8] = include_bytes!("../../assets/seeta_fd_frontal_v1.0.bin");

/// The window SeetaFace classifies, pixels: the smallest face it finds in the image it is given.
const WINDOW: f32 = 40.0;
/// The full-frame search runs on a copy whose longer side is at most this many pixels: faces
/// from an eighth of the frame's longer side up (80 px in a 640 x 480 frame).
const FRAME_SIDE: usize = 320;
/// When that finds nothing, once more on a copy this long: faces down to a twelfth.
const SMALL_FACE_SIDE: usize = 480;
/// Scale step of the full-frame pyramid (0.8 costs 2.1 times as much on a 640 x 480 frame:
/// `cargo bench --bench detect`).
const FRAME_STEP: f32 = 0.75;
/// Window strides of the full-frame search, pixels, tried in turn until one finds a face. Most
/// of a search's time goes to the windows its first stage passes on, which cluster around each
/// face, and a stride of 8 passes a quarter as many as SeetaFace's 4; the few faces only the
/// finer stride finds (3 of HELEN's 165) still are (`cargo bench --bench detect`).
const FRAME_STRIDES: [u32; 2] = [8, 4];
/// Window stride of the verification crop's search, pixels.
const VERIFY_STRIDE: u32 = 4;
/// Scale step of the verification crop's pyramid.
const VERIFY_STEP: f32 = 0.8;
/// Sizes of the tracked face's landmark box in the verification crop, pixels, tried in turn: a
/// frontal face is confirmed at the smaller (the cheaper search), a turned one, whose box is
/// narrower than its landmarks', often only at the larger (`cargo bench --bench detect`: the
/// synthetic head's true shapes 30 % at 40 px, 94 % at 48 px; franck's 100 % at either).
const VERIFY_FACE_PX: [f32; 2] = [40.0, 48.0];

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

    /// This box (in an image scaled by `scale` and cropped at `origin`) in frame pixels.
    fn to_frame(self, origin: Vec2, scale: f32) -> FaceBox {
        FaceBox {
            x: self.x / scale + origin.x,
            y: self.y / scale + origin.y,
            width: self.width / scale,
            height: self.height / scale,
            score: self.score,
        }
    }
}

/// One configured SeetaFace search.
struct Search(Box<dyn rustface::Detector>);

impl Search {
    /// A search with pyramid step `step` and window stride `stride` (pixels).
    fn new(step: f32, stride: u32) -> Search {
        static MODEL: OnceLock<rustface::Model> = OnceLock::new();
        let model = MODEL.get_or_init(|| {
            rustface::read_model(SEETA_MODEL).expect("the embedded SeetaFace model is valid")
        });
        let mut inner = rustface::create_detector_with_model(model.clone());
        inner.set_score_thresh(2.0);
        inner.set_pyramid_scale_factor(step);
        let mut search = Search(inner);
        search.stride(stride);
        search
    }

    /// Sets the stride of the windows classified, pixels each way.
    fn stride(&mut self, px: u32) -> &mut Search {
        self.0.set_slide_window_step(px, px);
        self
    }

    /// Faces in `img` (its own pixels), any order.
    fn run(&mut self, img: &GrayImage) -> Vec<FaceBox> {
        if img.width < WINDOW as usize || img.height < WINDOW as usize {
            return Vec::new();
        }
        let bytes = img.to_luma8();
        let data = rustface::ImageData::new(bytes.as_raw(), img.width as u32, img.height as u32);
        self.0
            .detect(&data)
            .into_iter()
            .map(|f| {
                let b = f.bbox();
                FaceBox {
                    x: b.x() as f32,
                    y: b.y() as f32,
                    width: b.width() as f32,
                    height: b.height() as f32,
                    score: f.score() as f32,
                }
            })
            .collect()
    }

    /// Faces in `img` shrunk so its longer side is at most `side`, in frame pixels.
    fn run_shrunk(&mut self, img: &GrayImage, side: usize) -> Vec<FaceBox> {
        let longer = img.width.max(img.height);
        if longer <= side {
            return self.run(img);
        }
        let scale = side as f32 / longer as f32;
        let w = ((img.width as f32 * scale).round() as usize).max(1);
        let h = ((img.height as f32 * scale).round() as usize).max(1);
        let small = img.resampled(Vec2::ZERO, scale, w, h);
        self.run(&small)
            .into_iter()
            .map(|b| b.to_frame(Vec2::ZERO, scale))
            .collect()
    }

    /// Faces in a square crop centred on `centre`, scaled so that `size` frame pixels become
    /// `face_px`, with a border of half that size around; in frame pixels.
    fn run_around(
        &mut self,
        img: &GrayImage,
        centre: Vec2,
        size: f32,
        face_px: f32,
    ) -> Vec<FaceBox> {
        let scale = face_px / size.max(1.0);
        let origin = centre - Vec2::splat(size);
        let side = (2.0 * face_px).ceil() as usize;
        let crop = img.resampled(origin, scale, side, side);
        self.run(&crop)
            .into_iter()
            .map(|b| b.to_frame(origin, scale))
            .collect()
    }
}

pub struct Detector {
    /// The full-frame search.
    frame: Search,
    /// The search in a small crop around a tracked shape.
    verify: Search,
}

impl Default for Detector {
    fn default() -> Self {
        Self::new()
    }
}

impl Detector {
    pub fn new() -> Detector {
        Detector {
            frame: Search::new(FRAME_STEP, FRAME_STRIDES[0]),
            // The crop bounds the face's size.
            verify: Search::new(VERIFY_STEP, VERIFY_STRIDE),
        }
    }

    /// All faces found in the whole frame, best score first. An image too small to hold a face
    /// gives none.
    pub fn detect(&mut self, img: &GrayImage) -> Vec<FaceBox> {
        let mut faces = Vec::new();
        for px in FRAME_STRIDES {
            faces = self.frame.stride(px).run_shrunk(img, FRAME_SIDE);
            if !faces.is_empty() {
                break;
            }
        }
        if faces.is_empty() && img.width.max(img.height) > FRAME_SIDE {
            let finest = FRAME_STRIDES[FRAME_STRIDES.len() - 1];
            faces = self.frame.stride(finest).run_shrunk(img, SMALL_FACE_SIDE);
        }
        faces.sort_by(|a, b| b.score.total_cmp(&a.score));
        faces
    }

    /// Looks for a face in a small crop around `s` (a tracked shape: is it still a face?);
    /// returns the box (frame pixels) if one holding the shape's centroid is found.
    pub fn verify(&mut self, img: &GrayImage, s: &Shape) -> Option<FaceBox> {
        let (min, max) = s.bbox();
        let size = (max - min).max_element();
        let c = s.centroid();
        VERIFY_FACE_PX.iter().find_map(|&px| {
            self.verify
                .run_around(img, 0.5 * (min + max), size, px)
                .into_iter()
                .find(|b| b.contains(c))
        })
    }
}
