//! 3D metrics: e3D and pose (rotation) error.
