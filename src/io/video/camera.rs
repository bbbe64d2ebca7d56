//! Webcams: the devices there are, their modes, and a [`LiveSource`] on one of them, through
//! `nokhwa` (Linux V4L2, macOS AVFoundation, Windows Media Foundation).
//!
//! Device support is compiled in where the `camera` feature is on (the default on macOS and
//! Windows, which need nothing outside cargo; on Linux it needs `libclang-dev` for the V4L2
//! bindings, so it is opt-in there). Without it, [`list`] and [`open`] say how to get it. The
//! pixel formats cameras send are decoded here ([`decode`], always compiled, so the conversions
//! are tested without a camera): MJPEG, YUYV, NV12, grey, RGB and BGR.

use super::live::LiveSource;
use crate::error::{Error, Result};
use image::RgbImage;

/// Whether this build can open cameras.
pub const SUPPORTED: bool = cfg!(any(
    feature = "camera",
    target_os = "macos",
    target_os = "windows"
));

/// The pixel formats a camera may send.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum PixelFormat {
    Mjpeg,
    Yuyv,
    Nv12,
    Gray,
    Rgb,
    Bgr,
}

impl PixelFormat {
    pub fn name(self) -> &'static str {
        match self {
            PixelFormat::Mjpeg => "MJPEG",
            PixelFormat::Yuyv => "YUYV",
            PixelFormat::Nv12 => "NV12",
            PixelFormat::Gray => "GRAY",
            PixelFormat::Rgb => "RGB",
            PixelFormat::Bgr => "BGR",
        }
    }
}

/// One way a camera can stream.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct CameraMode {
    pub width: u32,
    pub height: u32,
    pub fps: u32,
    pub format: PixelFormat,
}

impl std::fmt::Display for CameraMode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} x {} at {} fps, {}",
            self.width,
            self.height,
            self.fps,
            self.format.name()
        )
    }
}

impl CameraMode {
    /// The mode closest to 640 x 480 at 30 fps (what the method is tuned for), preferring
    /// MJPEG (less USB bandwidth) over YUYV when both are there.
    pub fn preferred(modes: &[CameraMode]) -> Option<CameraMode> {
        modes.iter().copied().min_by_key(|m| {
            let size = (m.width as i64 * m.height as i64 - 640 * 480).abs();
            let fps = (m.fps as i64 - 30).abs();
            (size, fps, m.format != PixelFormat::Mjpeg)
        })
    }
}

/// A camera found on this machine.
#[derive(Clone, Debug, PartialEq)]
pub struct CameraDevice {
    /// What `facetrace track --camera N` and [`open`] take.
    pub index: usize,
    pub name: String,
    /// The backend's description (e.g. the V4L2 device path and driver).
    pub description: String,
    /// The modes it offers in a format decoded here, largest first; empty when it could not be
    /// asked (then `modes_error` says why).
    pub modes: Vec<CameraMode>,
    pub modes_error: Option<String>,
}

/// The cameras on this machine (an empty list when there are none).
pub fn list() -> Result<Vec<CameraDevice>> {
    backend::list()
}

/// Opens camera `index` in `mode` (None: [`CameraMode::preferred`]); a clear error when there
/// is no such camera, it is in use, or it refuses the mode.
pub fn open(index: usize, mode: Option<CameraMode>) -> Result<Box<dyn LiveSource>> {
    backend::open(index, mode)
}

#[cfg(any(feature = "camera", target_os = "macos", target_os = "windows"))]
use device as backend;

/// A build without camera support: every call says how to get it.
#[cfg(not(any(feature = "camera", target_os = "macos", target_os = "windows")))]
mod backend {
    use super::{CameraDevice, CameraMode, LiveSource};
    use crate::error::{Error, Result};

    fn unsupported() -> Error {
        Error::Camera {
            device: "support".into(),
            msg: "this build has no camera support: on Linux, install libclang-dev (Debian, \
                  Ubuntu) or clang (Fedora) and rebuild with `--features camera`"
                .into(),
        }
    }

    pub fn list() -> Result<Vec<CameraDevice>> {
        Err(unsupported())
    }

    pub fn open(_: usize, _: Option<CameraMode>) -> Result<Box<dyn LiveSource>> {
        Err(unsupported())
    }
}

/// The "no camera N" error: none at all, or fewer than asked.
pub fn not_found(index: usize, found: usize) -> Error {
    Error::Camera {
        device: index.to_string(),
        msg: match found {
            0 => "no camera found on this machine".into(),
            n => format!(
                "not found: there {} {n} (0..{}; `facetrace cameras` lists them)",
                if n == 1 { "is" } else { "are" },
                n - 1
            ),
        },
    }
}

/// One frame as the camera sent it, in RGB. `data` must be a whole frame of `format` at
/// `width` x `height` (MJPEG: one JPEG picture of that size).
pub fn decode(format: PixelFormat, width: u32, height: u32, data: &[u8]) -> Result<RgbImage> {
    let bad = |msg: String| Error::Camera {
        device: "frame".into(),
        msg,
    };
    let (w, h) = (width as usize, height as usize);
    let need = match format {
        PixelFormat::Mjpeg => 0,
        PixelFormat::Yuyv => w.div_ceil(2) * 4 * h,
        PixelFormat::Nv12 => w * h + w.div_ceil(2) * 2 * h.div_ceil(2),
        PixelFormat::Gray => w * h,
        PixelFormat::Rgb | PixelFormat::Bgr => 3 * w * h,
    };
    if data.len() < need {
        return Err(bad(format!(
            "a {width} x {height} {} frame takes {need} bytes, the camera sent {}",
            format.name(),
            data.len()
        )));
    }
    let rgb = match format {
        PixelFormat::Mjpeg => {
            let img = image::load_from_memory_with_format(data, image::ImageFormat::Jpeg)
                .map_err(|e| bad(format!("MJPEG frame cannot be decoded: {e}")))?
                .to_rgb8();
            if img.dimensions() != (width, height) {
                return Err(bad(format!(
                    "MJPEG frame is {} x {}, the mode {width} x {height}",
                    img.width(),
                    img.height()
                )));
            }
            img
        }
        PixelFormat::Yuyv => {
            let row = w.div_ceil(2) * 4;
            RgbImage::from_fn(width, height, |x, y| {
                let (x, y) = (x as usize, y as usize);
                let p = &data[y * row + (x / 2) * 4..][..4];
                image::Rgb(super::yuv_to_rgb(p[(x % 2) * 2], p[1], p[3], false))
            })
        }
        PixelFormat::Nv12 => {
            let (luma, chroma) = data.split_at(w * h);
            let row = w.div_ceil(2) * 2;
            RgbImage::from_fn(width, height, |x, y| {
                let (x, y) = (x as usize, y as usize);
                let c = &chroma[(y / 2) * row + (x / 2) * 2..][..2];
                image::Rgb(super::yuv_to_rgb(luma[y * w + x], c[0], c[1], false))
            })
        }
        PixelFormat::Gray => RgbImage::from_fn(width, height, |x, y| {
            let v = data[y as usize * w + x as usize];
            image::Rgb([v, v, v])
        }),
        PixelFormat::Rgb => RgbImage::from_raw(width, height, data[..need].to_vec())
            .expect("the length was checked"),
        PixelFormat::Bgr => RgbImage::from_fn(width, height, |x, y| {
            let p = &data[(y as usize * w + x as usize) * 3..][..3];
            image::Rgb([p[2], p[1], p[0]])
        }),
    };
    Ok(rgb)
}

#[cfg(any(feature = "camera", target_os = "macos", target_os = "windows"))]
mod device {
    use super::{decode, not_found, CameraDevice, CameraMode, PixelFormat};
    use crate::error::{Error, Result};
    use crate::io::video::live::{LiveFrame, LiveInfo, LiveSource};
    use crate::io::video::Frame;
    use nokhwa::pixel_format::RgbFormat;
    use nokhwa::utils::{
        ApiBackend, CameraFormat, CameraIndex, FrameFormat, RequestedFormat, RequestedFormatType,
    };
    use std::time::{Duration, Instant};

    fn pixel_format(f: FrameFormat) -> PixelFormat {
        match f {
            FrameFormat::MJPEG => PixelFormat::Mjpeg,
            FrameFormat::YUYV => PixelFormat::Yuyv,
            FrameFormat::NV12 => PixelFormat::Nv12,
            FrameFormat::GRAY => PixelFormat::Gray,
            FrameFormat::RAWRGB => PixelFormat::Rgb,
            FrameFormat::RAWBGR => PixelFormat::Bgr,
        }
    }

    fn frame_format(f: PixelFormat) -> FrameFormat {
        match f {
            PixelFormat::Mjpeg => FrameFormat::MJPEG,
            PixelFormat::Yuyv => FrameFormat::YUYV,
            PixelFormat::Nv12 => FrameFormat::NV12,
            PixelFormat::Gray => FrameFormat::GRAY,
            PixelFormat::Rgb => FrameFormat::RAWRGB,
            PixelFormat::Bgr => FrameFormat::RAWBGR,
        }
    }

    fn mode_of(f: &CameraFormat) -> CameraMode {
        CameraMode {
            width: f.width(),
            height: f.height(),
            fps: f.frame_rate(),
            format: pixel_format(f.format()),
        }
    }

    /// macOS asks the user once for access to the camera; elsewhere this returns at once.
    fn permission() -> Result<()> {
        let (tx, rx) = std::sync::mpsc::channel();
        let tx = std::sync::Mutex::new(tx);
        nokhwa::nokhwa_initialize(move |granted| {
            let _ = tx.lock().map(|t| t.send(granted));
        });
        match rx.recv_timeout(Duration::from_secs(60)) {
            Ok(true) => Ok(()),
            _ => Err(Error::Camera {
                device: "access".into(),
                msg: "access to the camera was not granted (on macOS: System Settings, Privacy \
                      & Security, Camera)"
                    .into(),
            }),
        }
    }

    /// The camera's own words, made plain where the cause is known.
    fn explain(device: &str, what: &str, e: nokhwa::NokhwaError) -> Error {
        let text = e.to_string();
        let lower = text.to_lowercase();
        let msg = if lower.contains("busy") || lower.contains("os error 16") {
            format!("{what}: it is in use by another program ({text})")
        } else if lower.contains("permission") || lower.contains("os error 13") {
            format!("{what}: permission denied; on Linux, join the `video` group ({text})")
        } else {
            format!("{what}: {text}")
        };
        Error::Camera {
            device: device.into(),
            msg,
        }
    }

    pub fn list() -> Result<Vec<CameraDevice>> {
        permission()?;
        let infos = nokhwa::query(ApiBackend::Auto).map_err(|e| explain("list", "query", e))?;
        Ok(infos
            .iter()
            .enumerate()
            .map(|(index, info)| {
                let (modes, modes_error) = match modes(info.index()) {
                    Ok(m) => (m, None),
                    Err(e) => (Vec::new(), Some(e.to_string())),
                };
                CameraDevice {
                    index,
                    name: info.human_name(),
                    description: info.description().to_string(),
                    modes,
                    modes_error,
                }
            })
            .collect())
    }

    /// A camera's modes: open it (without streaming) and ask.
    fn modes(index: &CameraIndex) -> Result<Vec<CameraMode>> {
        let request = RequestedFormat::new::<RgbFormat>(RequestedFormatType::None);
        let name = index.as_string();
        let mut cam = nokhwa::Camera::new(index.clone(), request)
            .map_err(|e| explain(&name, "cannot open", e))?;
        let mut modes: Vec<CameraMode> = cam
            .compatible_camera_formats()
            .map_err(|e| explain(&name, "cannot list its modes", e))?
            .iter()
            .map(mode_of)
            .collect();
        modes.sort_by(|a, b| b.cmp(a));
        modes.dedup();
        Ok(modes)
    }

    pub fn open(index: usize, mode: Option<CameraMode>) -> Result<Box<dyn LiveSource>> {
        permission()?;
        let infos = nokhwa::query(ApiBackend::Auto).map_err(|e| explain("list", "query", e))?;
        let info = infos
            .get(index)
            .ok_or_else(|| not_found(index, infos.len()))?;
        let device = format!("{index} ({})", info.human_name());
        let offered = modes(info.index())?;
        let mode = match mode {
            Some(m) if offered.contains(&m) => m,
            Some(m) => {
                let list: Vec<String> = offered.iter().map(|m| m.to_string()).collect();
                return Err(Error::Camera {
                    device,
                    msg: format!("does not offer {m}; it offers: {}", list.join("; ")),
                });
            }
            None => CameraMode::preferred(&offered).ok_or_else(|| Error::Camera {
                device: device.clone(),
                msg: "offers no mode in a pixel format facetrace decodes".into(),
            })?,
        };
        let wanted =
            CameraFormat::new_from(mode.width, mode.height, frame_format(mode.format), mode.fps);
        let request = RequestedFormat::new::<RgbFormat>(RequestedFormatType::Exact(wanted));
        let mut camera = nokhwa::Camera::new(info.index().clone(), request)
            .map_err(|e| explain(&device, &format!("refused {mode}"), e))?;
        camera
            .open_stream()
            .map_err(|e| explain(&device, "cannot start streaming", e))?;
        // What the camera settled on may differ from what was asked.
        let mode = mode_of(&camera.camera_format());
        Ok(Box::new(CameraSource {
            info: LiveInfo {
                name: format!("{} ({})", info.human_name(), info.description()),
                width: mode.width,
                height: mode.height,
                fps: mode.fps as f64,
                format: mode.format.name().into(),
            },
            camera: OwnedCamera(camera),
            mode,
            first: None,
            next: 0,
        }))
    }

    /// A camera moved once to the capture thread and used there alone.
    struct OwnedCamera(nokhwa::Camera);

    // SAFETY: nokhwa declares its `Camera` Send only with its threaded feature (which wraps it
    // in a lock for use from several threads). Here it is opened on one thread, moved once into
    // the capture thread and used from that thread alone until dropped, never shared.
    unsafe impl Send for OwnedCamera {}

    struct CameraSource {
        info: LiveInfo,
        camera: OwnedCamera,
        mode: CameraMode,
        /// The first frame's device timestamp (or arrival, where the backend gives none).
        first: Option<(Option<Duration>, Instant)>,
        next: usize,
    }

    impl LiveSource for CameraSource {
        fn info(&self) -> &LiveInfo {
            &self.info
        }

        fn next_frame(&mut self) -> Result<Option<LiveFrame>> {
            let buffer = self
                .camera
                .0
                .frame()
                .map_err(|e| explain(&self.info.name, "stopped delivering frames", e))?;
            let arrived = Instant::now();
            let res = buffer.resolution();
            let rgb = decode(
                pixel_format(buffer.source_frame_format()),
                res.width(),
                res.height(),
                buffer.buffer(),
            )
            .map_err(|e| Error::Camera {
                device: self.info.name.clone(),
                msg: format!("{} ({})", e, self.mode),
            })?;
            let device_time = buffer.capture_timestamp();
            let (t0, a0) = *self.first.get_or_insert((device_time, arrived));
            let timestamp_s = match (device_time, t0) {
                (Some(t), Some(t0)) => t.saturating_sub(t0).as_secs_f64(),
                _ => arrived.duration_since(a0).as_secs_f64(),
            };
            // The device's frame numbers are not exposed: frames are counted as they come.
            let index = self.next;
            self.next += 1;
            Ok(Some(LiveFrame {
                frame: Frame {
                    index,
                    timestamp_s,
                    rgb,
                },
                arrived,
            }))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gradient() -> RgbImage {
        RgbImage::from_fn(16, 8, |x, y| {
            image::Rgb([(x * 15) as u8, (y * 30) as u8, (255 - x * 10) as u8])
        })
    }

    /// The image as a camera would send it in `format`, through our own converters' inverse.
    fn encode(img: &RgbImage, format: PixelFormat) -> Vec<u8> {
        let (w, h) = img.dimensions();
        let yuv = |x: u32, y: u32| crate::io::video::rgb_to_yuv_f32(img.get_pixel(x, y).0);
        match format {
            PixelFormat::Yuyv => (0..h)
                .flat_map(|y| (0..w).step_by(2).map(move |x| (x, y)))
                .flat_map(|(x, y)| {
                    let (a, b) = (yuv(x, y), yuv(x + 1, y));
                    let u = (a[1] + b[1]) / 2.0;
                    let v = (a[2] + b[2]) / 2.0;
                    [a[0], u, b[0], v].map(|c| c.round() as u8)
                })
                .collect(),
            PixelFormat::Bgr => img.pixels().flat_map(|p| [p[2], p[1], p[0]]).collect(),
            PixelFormat::Mjpeg => {
                let mut out = std::io::Cursor::new(Vec::new());
                img.write_to(&mut out, image::ImageFormat::Jpeg).unwrap();
                out.into_inner()
            }
            _ => unreachable!("not used"),
        }
    }

    fn max_diff(a: &RgbImage, b: &RgbImage) -> i32 {
        a.as_raw()
            .iter()
            .zip(b.as_raw())
            .map(|(&p, &q)| (p as i32 - q as i32).abs())
            .max()
            .unwrap()
    }

    #[test]
    fn camera_pixel_formats_decode_to_the_picture_sent() {
        let img = gradient();
        for (format, tolerance) in [
            (PixelFormat::Bgr, 0),
            (PixelFormat::Yuyv, 12),
            (PixelFormat::Mjpeg, 24),
        ] {
            let data = encode(&img, format);
            let back = decode(format, 16, 8, &data).unwrap();
            let d = max_diff(&img, &back);
            assert!(d <= tolerance, "{format:?}: differs by {d}");
        }
        let grey = decode(PixelFormat::Gray, 2, 1, &[10, 200]).unwrap();
        assert_eq!(grey.as_raw(), &[10, 10, 10, 200, 200, 200]);
        // NV12 of a flat grey: luma 126 with neutral chroma.
        let nv12 = decode(PixelFormat::Nv12, 2, 2, &[126, 126, 126, 126, 128, 128]).unwrap();
        assert!(nv12.pixels().all(|p| p.0 == [128, 128, 128]), "{nv12:?}");
    }

    #[test]
    fn short_or_broken_frames_are_errors_that_say_what_was_expected() {
        let e = decode(PixelFormat::Yuyv, 640, 480, &[0; 1000]).unwrap_err();
        assert!(e.to_string().contains("614400 bytes"), "{e}");
        let e = decode(PixelFormat::Mjpeg, 640, 480, b"\xff\xd8 not a jpeg").unwrap_err();
        assert!(e.to_string().contains("MJPEG"), "{e}");
        let jpeg = encode(&gradient(), PixelFormat::Mjpeg);
        let e = decode(PixelFormat::Mjpeg, 640, 480, &jpeg).unwrap_err();
        assert!(e.to_string().contains("16 x 8"), "{e}");
    }

    #[test]
    fn the_preferred_mode_is_640_by_480_at_30_in_mjpeg() {
        let m = |width, height, fps, format| CameraMode {
            width,
            height,
            fps,
            format,
        };
        let modes = [
            m(1280, 720, 30, PixelFormat::Mjpeg),
            m(640, 480, 30, PixelFormat::Yuyv),
            m(640, 480, 30, PixelFormat::Mjpeg),
            m(640, 480, 15, PixelFormat::Mjpeg),
        ];
        assert_eq!(CameraMode::preferred(&modes), Some(modes[2]));
        assert_eq!(CameraMode::preferred(&[]), None);
        assert_eq!(
            not_found(2, 1).to_string(),
            "camera 2: not found: there is 1 (0..0; `facetrace cameras` lists them)"
        );
        assert!(not_found(0, 0).to_string().contains("no camera found"));
    }
}
