//! OpenH264 through its raw API, for two things its safe wrapper hides: error concealment (a
//! damaged slice is patched from the pictures around it, as players do, instead of losing the
//! picture and every one that refers to it), and the tag of each picture leaving the reorder
//! buffer, so that a picture the decoder drops cannot shift the display index of those after it.
//!
//! What it cannot conceal: OpenH264 refuses to decode a B-slice whose reference pictures were
//! concealed, and a picture predicted from a concealed one counts as concealed, so in a damaged
//! stream with B-frames (High profile) the B-frames from the damage to the next undamaged IDR
//! frame are lost (and reported). FFmpeg's decoder (`--ffmpeg` in an `ffmpeg` build) conceals
//! them.

use std::os::raw::c_void;
use std::ptr::{null, null_mut};

use image::RgbImage;
use openh264::decoder::{Decoder, DecoderConfig, Flush};
use openh264::OpenH264API;
use openh264_sys2 as sys;

use super::chroma_pairs_to_rgb;

pub(crate) struct H264Decoder {
    dec: Decoder,
    /// SPS and PPS (Annex B), fed before the first unit and again after the decoder resets
    /// itself, which forgets them.
    param_sets: Vec<u8>,
    need_params: bool,
}

/// A decoded picture, borrowed from the decoder until its next call.
pub(crate) struct Picture<'a> {
    /// The tag given with the access unit it came from.
    pub tag: u64,
    pub width: usize,
    pub height: usize,
    planes: [&'a [u8]; 3],
    /// Luma and chroma row strides.
    strides: [usize; 2],
}

impl H264Decoder {
    pub fn new(param_sets: Vec<u8>) -> Result<H264Decoder, String> {
        let config = DecoderConfig::new().flush_after_decode(Flush::NoFlush);
        let mut dec = Decoder::with_api_config(OpenH264API::from_source(), config)
            .map_err(|e| format!("cannot start the H.264 decoder: {e}"))?;
        // Concealment across IDR frames: a damaged keyframe is patched too, not frozen on.
        let mut idc: sys::DECODER_OPTION = sys::ERROR_CON_SLICE_MV_COPY_CROSS_IDR;
        // SAFETY: set_option on the live decoder with a pointer to an int, as the option expects.
        let ret = unsafe {
            dec.raw_api().set_option(
                sys::DECODER_OPTION_ERROR_CON_IDC,
                (&mut idc as *mut sys::DECODER_OPTION).cast::<c_void>(),
            )
        };
        if ret != 0 {
            return Err(format!(
                "the H.264 decoder refused error concealment ({ret})"
            ));
        }
        Ok(H264Decoder {
            dec,
            param_sets,
            need_params: true,
        })
    }

    /// Decodes one access unit (Annex B) tagged `tag` (not 0), handing each picture the decoder
    /// releases to `each` (its own tag says which it is). Returns what was wrong with this unit,
    /// if anything (a concealed picture comes with a complaint).
    pub fn decode(
        &mut self,
        packet: &[u8],
        tag: u64,
        each: &mut dyn FnMut(&Picture<'_>),
    ) -> Option<String> {
        // DecodeFrameNoDelay's two steps (the unit, then an empty call that completes it), made
        // here: after damage the first can release a picture that the second would overwrite.
        let mut state = sys::dsErrorFree;
        if self.need_params {
            let params = std::mem::take(&mut self.param_sets);
            state |= self.call(&params, tag, each);
            self.param_sets = params;
        }
        state |= self.call(packet, tag, each) | self.call(&[], tag, each);
        self.need_params =
            state & (sys::dsNoParamSets | sys::dsOutOfMemory | sys::dsRefListNullPtrs) != 0;
        (state != sys::dsErrorFree).then(|| describe(state))
    }

    fn call(
        &mut self,
        packet: &[u8],
        tag: u64,
        each: &mut dyn FnMut(&Picture<'_>),
    ) -> sys::DECODING_STATE {
        let mut dst = [null_mut::<u8>(); 3];
        let mut info = sys::SBufferInfo {
            uiInBsTimeStamp: tag,
            ..Default::default()
        };
        let src = if packet.is_empty() {
            null()
        } else {
            packet.as_ptr()
        };
        // SAFETY: the packet outlives the call; dst and info are the out-parameters it fills,
        // and the picture they describe is used before the decoder is called again.
        unsafe {
            let state = self.dec.raw_api().decode_frame2(
                src,
                packet.len() as i32,
                dst.as_mut_ptr(),
                &mut info,
            );
            if let Some(p) = picture(&dst, &info) {
                each(&p);
            }
            state
        }
    }

    /// The next picture still held for reordering, at the end of the stream.
    pub fn flush(&mut self) -> Option<Picture<'_>> {
        // SAFETY: the raw API is unsafe for the options the decoder relies on; none is set.
        let raw = unsafe { self.dec.raw_api() };
        let mut held: sys::DECODER_OPTION = 0;
        // SAFETY: get_option with a pointer to an int, as the option expects.
        let ret = unsafe {
            raw.get_option(
                sys::DECODER_OPTION_NUM_OF_FRAMES_REMAINING_IN_BUFFER,
                (&mut held as *mut sys::DECODER_OPTION).cast::<c_void>(),
            )
        };
        if ret != 0 || held <= 0 {
            return None;
        }
        let mut dst = [null_mut::<u8>(); 3];
        let mut info = sys::SBufferInfo::default();
        // SAFETY: as in decode.
        unsafe {
            raw.flush_frame(dst.as_mut_ptr(), &mut info);
            picture(&dst, &info)
        }
    }
}

/// The picture the decoder's out-parameters describe, if they describe one.
///
/// # Safety
/// `dst` and `info` must come from the decoder's last call, and the decoder must not be called
/// again while the picture lives.
unsafe fn picture<'a>(dst: &[*mut u8; 3], info: &sys::SBufferInfo) -> Option<Picture<'a>> {
    // SAFETY: the union holds the system buffer for the I420 output we ask for.
    let b = unsafe { info.UsrData.sSystemBuffer };
    if info.iBufferStatus != 1
        || dst.iter().any(|p| p.is_null())
        || b.iFormat != sys::videoFormatI420
        || b.iWidth <= 0
        || b.iHeight <= 0
        || b.iStride[0] < b.iWidth
        || b.iStride[1] < (b.iWidth + 1) / 2
    {
        return None;
    }
    let (w, h) = (b.iWidth as usize, b.iHeight as usize);
    let strides = [b.iStride[0] as usize, b.iStride[1] as usize];
    let chroma = strides[1] * h.div_ceil(2);
    // SAFETY: the decoder's planes hold `stride * rows` bytes each.
    let planes = unsafe {
        [
            std::slice::from_raw_parts(dst[0], strides[0] * h),
            std::slice::from_raw_parts(dst[1], chroma),
            std::slice::from_raw_parts(dst[2], chroma),
        ]
    };
    Some(Picture {
        tag: info.uiOutYuvTimeStamp,
        width: w,
        height: h,
        planes,
        strides,
    })
}

impl Picture<'_> {
    /// BT.601 limited range, as H.264 streams are unless they say otherwise.
    pub fn to_rgb(&self) -> RgbImage {
        let (w, h) = (self.width, self.height);
        let [yp, up, vp] = self.planes;
        let mut out = vec![0u8; w * h * 3];
        for (y, row) in out.chunks_exact_mut(w * 3).enumerate() {
            let luma = &yp[y * self.strides[0]..][..w];
            let c = (y / 2) * self.strides[1];
            let (u, v) = (&up[c..][..w.div_ceil(2)], &vp[c..][..w.div_ceil(2)]);
            chroma_pairs_to_rgb(row, luma, u, v, false);
        }
        RgbImage::from_raw(w as u32, h as u32, out).expect("buffer matches size")
    }
}

/// The decoder's state bits in words.
fn describe(state: sys::DECODING_STATE) -> String {
    let names = [
        (sys::dsFramePending, "frame incomplete"),
        (sys::dsRefLost, "reference lost"),
        (sys::dsBitstreamError, "bitstream error"),
        (sys::dsDepLayerLost, "dependency layer lost"),
        (sys::dsNoParamSets, "no parameter sets"),
        (sys::dsDataErrorConcealed, "concealed"),
        (sys::dsRefListNullPtrs, "reference list broken"),
        (sys::dsInvalidArgument, "invalid argument"),
        (sys::dsOutOfMemory, "out of memory"),
    ];
    let words: Vec<&str> = names
        .iter()
        .filter(|(bit, _)| state & bit != 0)
        .map(|(_, w)| *w)
        .collect();
    format!("H.264 decoder error ({})", words.join(", "))
}
