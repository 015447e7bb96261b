//! Image files: OpenEXR with the beauty and noise layers, PNG previews.
//!
//! Both encoders read the image a band of rows at a time ([`Bands`]), so
//! that a farm can encode a large image from its stored tiles while
//! holding one row of tiles, never the image.

pub mod exr;
pub mod png;

use thiserror::Error;

use crate::accum::{TileRect, TileSums};

#[derive(Debug, Error)]
pub enum OutputError {
    #[error("EXR: {0}")]
    Exr(String),
    #[error("PNG: {0}")]
    Png(String),
    #[error("I/O on {path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    /// The source of the pixel sums failed (a store read, say).
    #[error("reading the image's sums: {0}")]
    Source(String),
    /// Whoever consumed the encoded bytes went away (a client that hung up).
    #[error("the encoded bytes could not be delivered: {0}")]
    Sink(std::io::Error),
}

/// An image's pixel sums, handed out a band of whole rows at a time. An
/// encoder asks for the bands top to bottom and keeps one at a time.
pub trait Bands: Sync {
    /// Width and height of the image in pixels.
    fn size(&self) -> (u32, u32);

    /// The band of full-width rows holding image row `y` (counted from the
    /// image's top): its first row and its sums, whose rectangle is
    /// `width × rows` (its origin need not be the image's).
    fn band(&self, y: u32) -> Result<(u32, TileSums), OutputError>;
}

/// Rows per band of an image held in memory: small enough that a band's
/// converted values are little next to the sums themselves.
const MEMORY_BAND_ROWS: u32 = 64;

/// An image already in memory (a local render) is its own source; a band
/// is a copy of some of its rows.
impl Bands for TileSums {
    fn size(&self) -> (u32, u32) {
        (self.rect().width(), self.rect().height())
    }

    fn band(&self, y: u32) -> Result<(u32, TileSums), OutputError> {
        let r = self.rect();
        let first = y - y % MEMORY_BAND_ROWS;
        let rows = MEMORY_BAND_ROWS.min(r.height() - first);
        let rect = TileRect::new(r.x(), r.y() + first, r.width(), rows)
            .ok_or_else(|| OutputError::Source(format!("row {y} outside the image")))?;
        let band = self
            .crop(rect)
            .map_err(|e| OutputError::Source(e.to_string()))?;
        Ok((first, band))
    }
}
