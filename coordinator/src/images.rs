//! A job's image over HTTP: EXR and PNG encoded from the store a band of
//! rows at a time, on blocking threads, outside the scheduler's lock, and
//! streamed to the client as they are encoded through a bounded channel.
//! A download holds about one row of tiles and the blocks being
//! compressed, never the image, and reserves that much from the memory
//! budget before it starts.
//!
//! An EXR names the offset of every block in a table ahead of the blocks,
//! so it is encoded twice (`farm_core::output::exr::prepare`, then
//! `stream`): the first pass learns the table and the file's length (sent
//! as `Content-Length`) and finds a failed store read before the response
//! starts; both passes read one store snapshot, so they see the same sums.

use std::io::Write;

use axum::body::Body;
use axum::http::header;
use axum::response::{IntoResponse, Response};
use bytes::Bytes;
use farm_core::output::{Bands, OutputError, exr, png};
use farm_core::{TileGrid, TileRect, TileSums};
use tokio::sync::mpsc;

use crate::error::FarmError;
use crate::job::{JobId, JobRecord};
use crate::memory::Reservation;
use crate::scheduler::Scheduler;
use crate::store::ImageSnapshot;

/// Most rows of a band: a tile row of larger tiles is read in slices of
/// this many rows (each tile read once per slice), so a band stays small
/// however large the tiles.
const MAX_BAND_ROWS: u32 = 64;

/// Pieces of encoded bytes buffered between the encoder and the client:
/// what a slow client makes the coordinator hold.
const CHANNEL_PIECES: usize = 16;

/// Bytes per piece sent to the client (the encoder's writes are gathered
/// to this size).
const PIECE_BYTES: usize = 64 << 10;

/// Bytes a pixel takes while its band is encoded: its sums (80) and their
/// conversion to the layer's f32 values (20).
const BAND_BYTES_PER_PIXEL: u64 = 100;

/// A job's image as of one moment: what [`Scheduler::image`] hands out.
pub struct JobImage {
    /// The store as it was then.
    pub snapshot: ImageSnapshot,
    /// The job then (for the EXR's metadata).
    pub record: JobRecord,
    /// Its tiles.
    pub grid: TileGrid,
    /// The fewest samples any pixel had then (the EXR's `spp`).
    pub spp: u32,
}

/// What a download asks for.
#[derive(Clone, Copy, Debug)]
pub enum Format {
    Exr,
    /// A tonemapped preview with this exposure in stops.
    Png {
        exposure: f32,
    },
}

impl JobImage {
    fn meta(&self) -> exr::ExrMetadata {
        exr::ExrMetadata {
            spp: self.spp,
            seed: self.record.settings.seed,
            integrator: self.record.settings.integrator.name().to_string(),
            max_depth: self.record.settings.max_depth,
            scene_hash: self.record.scene_hash.clone(),
            renderers: self.record.renderers.clone(),
        }
    }

    fn band_rows(&self) -> u32 {
        self.grid.tile_size().min(MAX_BAND_ROWS)
    }

    /// Memory an encode of this image holds at its peak ([`encode_estimate`]).
    pub fn memory_estimate(&self) -> u64 {
        encode_estimate(self.grid.image().width(), self.grid.tile_size())
    }
}

/// Memory an encode of an image `width` pixels wide in tiles of
/// `tile_size` holds at its peak: a band, the tile being read into it, the
/// blocks being compressed (the exr crate compresses about one block per
/// core plus two; a block is 16 rows of 12 bytes a pixel, held raw and
/// compressed) and the channel's pieces.
pub fn encode_estimate(width: u32, tile_size: u32) -> u64 {
    let width = width as u64;
    let band = width * tile_size.min(MAX_BAND_ROWS) as u64 * BAND_BYTES_PER_PIXEL;
    let tile = (tile_size as u64).pow(2) * farm_core::ENCODED_PIXEL_BYTES as u64;
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get()) as u64;
    let blocks = (cores + 2) * 16 * width * 12 * 2;
    band + tile + blocks + ((CHANNEL_PIECES + 2) * PIECE_BYTES) as u64
}

impl Bands for JobImage {
    fn size(&self) -> (u32, u32) {
        let r = self.grid.image();
        (r.width(), r.height())
    }

    fn band(&self, y: u32) -> Result<(u32, TileSums), OutputError> {
        let image = self.grid.image();
        let tile_size = self.grid.tile_size();
        let (row, within) = (y / tile_size, y % tile_size);
        let rows_per_band = self.band_rows();
        let first = row * tile_size + within - within % rows_per_band;
        let end = (first + rows_per_band)
            .min((row + 1) * tile_size)
            .min(image.height());
        let rect = TileRect::new(0, first, image.width(), end - first)
            .ok_or_else(|| OutputError::Source(format!("row {y} is outside the image")))?;
        let mut band = TileSums::new(rect);
        let columns = self.grid.columns();
        for c in 0..columns {
            let index = row * columns + c;
            let tile_rect = self
                .grid
                .tile(index as usize)
                .ok_or_else(|| OutputError::Source(format!("no tile {index}")))?;
            let Some(tile) = self
                .snapshot
                .tile(self.record.id, index, tile_rect)
                .map_err(|e| OutputError::Source(e.to_string()))?
            else {
                continue;
            };
            let part = TileRect::new(tile_rect.x(), first, tile_rect.width(), end - first)
                .expect("a band's slice of a tile is not empty");
            let add = if part == tile_rect {
                band.add(&tile)
            } else {
                tile.crop(part).and_then(|slice| band.add(&slice))
            };
            add.map_err(|e| OutputError::Source(e.to_string()))?;
        }
        Ok((first, band))
    }
}

/// The response for a download of `job`'s image: 503 if the memory budget
/// cannot hold its encode now, else the bytes as they are encoded.
pub async fn download(
    scheduler: &Scheduler,
    job: JobId,
    format: Format,
) -> Result<Response, FarmError> {
    let image = scheduler.image(job).await?;
    let reservation = scheduler.memory().reserve(
        image.memory_estimate(),
        &format!("encoding the image of job {job}"),
    )?;
    let (tx, rx) = mpsc::channel::<Result<Bytes, std::io::Error>>(CHANNEL_PIECES);
    let body = Body::from_stream(futures_util::stream::unfold(rx, |mut rx| async move {
        rx.recv().await.map(|piece| (piece, rx))
    }));
    match format {
        Format::Exr => {
            let meta = image.meta();
            let (image, prepared) = tokio::task::spawn_blocking(move || {
                let prepared = exr::prepare(&image, &meta);
                (image, prepared)
            })
            .await
            .map_err(|e| FarmError::Invalid(format!("EXR encoding failed: {e}")))?;
            let prepared = prepared.map_err(|e| encode_failed("EXR", job, e))?;
            let len = prepared.len;
            spawn_encoder(reservation, tx, move |out| {
                let meta = image.meta();
                let mut sink = |bytes: &[u8]| out.write_all(bytes);
                exr::stream(&image, &meta, &prepared, &mut sink)
            });
            Ok((
                [
                    (header::CONTENT_TYPE, "image/x-exr".to_string()),
                    (header::CONTENT_LENGTH, len.to_string()),
                ],
                body,
            )
                .into_response())
        }
        Format::Png { exposure } => {
            spawn_encoder(reservation, tx, move |out| {
                png::encode_to(&image, exposure, out)
            });
            Ok(([(header::CONTENT_TYPE, "image/png")], body).into_response())
        }
    }
}

fn encode_failed(what: &str, job: JobId, e: OutputError) -> FarmError {
    match e {
        OutputError::Source(m) => FarmError::Store(crate::store::StoreError::Corrupt(format!(
            "reading the image of job {job}: {m}"
        ))),
        e => FarmError::Invalid(format!("{what} encoding of job {job} failed: {e}")),
    }
}

/// Runs `encode` on a blocking thread, its bytes going to the client in
/// pieces; the reservation is given back when it ends. A failure midway
/// (the client hung up, a store read failed) ends the body with an error,
/// so the client sees a broken download, never a short file taken for whole.
fn spawn_encoder(
    reservation: Reservation,
    tx: mpsc::Sender<Result<Bytes, std::io::Error>>,
    encode: impl FnOnce(&mut std::io::BufWriter<Pieces>) -> Result<(), OutputError> + Send + 'static,
) {
    tokio::task::spawn_blocking(move || {
        let _reservation = reservation;
        let mut out = std::io::BufWriter::with_capacity(PIECE_BYTES, Pieces(tx.clone()));
        let result = encode(&mut out).and_then(|()| out.flush().map_err(OutputError::Sink));
        match result {
            Ok(()) => {}
            Err(OutputError::Sink(e)) => {
                tracing::debug!(error = %e, "image download ended early (the client left)");
            }
            Err(e) => {
                tracing::error!(error = %e, "image encoding failed midway");
                let _ = tx.blocking_send(Err(std::io::Error::other(e.to_string())));
            }
        }
    });
}

/// The client's end of an encode: each write becomes a piece of the body.
/// Blocks while the channel is full, so a slow client slows the encoder
/// instead of growing a buffer.
pub struct Pieces(mpsc::Sender<Result<Bytes, std::io::Error>>);

impl Write for Pieces {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.0
            .blocking_send(Ok(Bytes::copy_from_slice(buf)))
            .map_err(|_| std::io::Error::new(std::io::ErrorKind::BrokenPipe, "client gone"))?;
        Ok(buf.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}
