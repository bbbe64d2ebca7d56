//! Stage 1 of the method (paper §1.1): the 68 facial landmarks of every frame. An Active Shape
//! Model ([`asm`]: the shape model, its profile search and the regression cascade facetrace
//! uses by default) searches each frame from the previous frame's shape; a face detector
//! ([`detect`]) starts it on the first frame, after a loss, and checks now and then that the
//! track is still a face; [`track`] runs the two through a video.

pub mod asm;
pub mod detect;
pub mod track;
