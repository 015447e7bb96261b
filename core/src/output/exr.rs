//! OpenEXR output. Part 0, `beauty`, holds the mean radiance as f32 `R`,
//! `G`, `B` (what every viewer shows); part 1, `noise`, holds `variance`
//! (of the pixel's mean luminance, σ²/n) and `samples` (sample count).
//! Render metadata travel in part 0's header as one `renderSettings`
//! attribute (a text vector of `key=value` entries). One attribute, not
//! five: the exr crate keeps custom attributes in a `HashMap` and writes
//! them in its random iteration order, and the same image must always be
//! the same bytes.

use std::collections::BTreeMap;
use std::io::{BufWriter, Cursor, Seek, SeekFrom, Write};
use std::sync::Mutex;

use ::exr::block::{BlockIndex, UncompressedBlock};
use ::exr::image::write::channels::{ChannelsWriter, WritableChannels};
use ::exr::math::RoundingMode;
use ::exr::meta::attribute::{ChannelDescription, ChannelList, LevelMode, SampleType};
use ::exr::meta::header::Header;
use ::exr::prelude::*;
use std::result::Result;

use super::{Bands, OutputError};
use crate::accum::{PixelSums, TileSums};

/// Name of the header attribute holding [`ExrMetadata`].
pub const SETTINGS_ATTRIBUTE: &str = "renderSettings";

/// Header attributes written with every image.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ExrMetadata {
    pub spp: u32,
    pub seed: u64,
    pub integrator: String,
    pub max_depth: u32,
    pub scene_hash: String,
    /// The renderer builds whose samples the image holds
    /// ([`RENDERER`](crate::RENDERER) names them); more than one if a farm
    /// of another build resumed the job, none if that is unknown. Written
    /// as one `renderers` entry, the builds separated by `"; "`.
    pub renderers: Vec<String>,
}

/// An EXR read back: what the tests compare.
#[derive(Clone, Debug, PartialEq)]
pub struct ExrImage {
    pub width: usize,
    pub height: usize,
    /// Row-major interleaved RGB of the beauty part.
    pub rgb: Vec<f32>,
    /// Per-pixel variance of the mean luminance, when present.
    pub variance: Option<Vec<f32>>,
    /// Per-pixel sample counts, when present.
    pub samples: Option<Vec<f32>>,
    /// The beauty part's custom attributes as text; the entries of
    /// [`SETTINGS_ATTRIBUTE`] appear under their own keys (`spp`, `seed`, …).
    pub attributes: BTreeMap<String, String>,
}

/// Encodes an image (full-image sums) as EXR bytes.
pub fn encode(sums: &TileSums, meta: &ExrMetadata) -> Result<Vec<u8>, OutputError> {
    let mut out = Cursor::new(Vec::new());
    encode_to(sums, meta, &mut out)?;
    Ok(out.into_inner())
}

/// Encodes the image `source` hands out band by band into `out`, holding
/// one band (and the blocks being compressed) at a time.
pub fn encode_to(
    source: &dyn Bands,
    meta: &ExrMetadata,
    out: impl Write + Seek,
) -> Result<(), OutputError> {
    let failure = Mutex::new(None);
    let image = image_of(source, meta, &failure);
    let result = image
        .write()
        .to_buffered(out)
        .map_err(|e| OutputError::Exr(e.to_string()));
    // A failed read leaves zeros in the file: report the read, not the file.
    drop(image);
    match failure.into_inner().unwrap_or_else(|e| e.into_inner()) {
        Some(e) => Err(e),
        None => result,
    }
}

/// What streaming an EXR needs to know before its first byte: the file
/// names the offset of every compressed block in a table ahead of the
/// blocks, and the offsets are known only once every block is compressed.
/// [`prepare`] encodes the image once and keeps just that table (and the
/// file's length); [`stream`] encodes it again and sends the bytes as they
/// come, the table filled in, so neither pass holds the file.
#[derive(Clone, Debug)]
pub struct Prepared {
    /// Length of the file in bytes.
    pub len: u64,
    /// (offset, bytes) the encoder went back and overwrote: the offset table.
    rewrites: Vec<(u64, Vec<u8>)>,
}

/// The first of the two passes of [`Prepared`]: encodes `source` into
/// nothing, keeping the file's length and its offset table.
pub fn prepare(source: &dyn Bands, meta: &ExrMetadata) -> Result<Prepared, OutputError> {
    let mut sizing = Sizing::default();
    encode_to(source, meta, BufWriter::new(&mut sizing))?;
    Ok(Prepared {
        len: sizing.end,
        rewrites: sizing.rewrites,
    })
}

/// The second pass: encodes `source` again (it must hand out the same
/// sums as for [`prepare`]) and gives `sink` the file's bytes in order,
/// [`Prepared::len`] of them in all.
pub fn stream(
    source: &dyn Bands,
    meta: &ExrMetadata,
    prepared: &Prepared,
    sink: &mut dyn FnMut(&[u8]) -> std::io::Result<()>,
) -> Result<(), OutputError> {
    let mut out = Patched {
        pos: 0,
        sent: 0,
        rewrites: &prepared.rewrites,
        sink,
        failed: None,
    };
    let result = encode_to(source, meta, BufWriter::with_capacity(1 << 16, &mut out));
    if let Some(e) = out.failed.take() {
        return Err(OutputError::Sink(e));
    }
    result?;
    if out.sent != prepared.len {
        return Err(OutputError::Exr(format!(
            "the second pass wrote {} bytes, the first {}: the sums changed in between",
            out.sent, prepared.len
        )));
    }
    Ok(())
}

/// The two layers of the file over `source`, with the metadata.
fn image_of<'a>(
    source: &'a dyn Bands,
    meta: &ExrMetadata,
    failure: &'a Mutex<Option<OutputError>>,
) -> Image<Layers<BandChannels<'a>>> {
    let (w, h) = source.size();
    let size = (w as usize, h as usize);
    let mut beauty_attrs = LayerAttributes::named("beauty");
    beauty_attrs.software_name = Some(Text::from("farm-core"));
    let mut settings = vec![
        format!("spp={}", meta.spp),
        format!("seed={}", meta.seed),
        format!("integrator={}", meta.integrator),
        format!("maxDepth={}", meta.max_depth),
        format!("sceneHash={}", meta.scene_hash),
    ];
    if !meta.renderers.is_empty() {
        settings.push(format!("renderers={}", meta.renderers.join("; ")));
    }
    beauty_attrs.other.insert(
        Text::from(SETTINGS_ATTRIBUTE),
        AttributeValue::TextVector(settings.iter().map(|s| Text::from(s.as_str())).collect()),
    );
    let channels = |part| BandChannels {
        source,
        part,
        failure,
    };
    let beauty = Layer::new(
        size,
        beauty_attrs,
        Encoding::SMALL_LOSSLESS,
        channels(Part::Beauty),
    );
    let noise = Layer::new(
        size,
        LayerAttributes::named("noise"),
        Encoding::SMALL_LOSSLESS,
        channels(Part::Noise),
    );
    Image::from_layers(
        ImageAttributes::new(IntegerBounds::from_dimensions(size)),
        SmallVec::from_vec(vec![beauty, noise]),
    )
}

/// Which layer a [`BandChannels`] feeds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Part {
    /// `B`, `G`, `R`: the mean radiance.
    Beauty,
    /// `samples`, `variance` (of the mean luminance).
    Noise,
}

impl Part {
    /// The layer's channels in file order (sorted by name, as the format
    /// wants them).
    fn names(self) -> &'static [&'static str] {
        match self {
            Part::Beauty => &["B", "G", "R"],
            Part::Noise => &["samples", "variance"],
        }
    }

    /// A pixel's values, in the order of [`names`](Self::names).
    fn values(self, p: &PixelSums, out: &mut [Vec<f32>]) {
        match self {
            Part::Beauty => {
                let m = p.mean();
                out[0].push(m[2]);
                out[1].push(m[1]);
                out[2].push(m[0]);
            }
            Part::Noise => {
                let se = p.standard_error();
                out[0].push(p.count as f32);
                out[1].push((se * se) as f32);
            }
        }
    }
}

/// One layer's channels, read from a [`Bands`] source as the encoder asks
/// for its blocks.
struct BandChannels<'a> {
    /// Where the sums come from.
    source: &'a dyn Bands,
    /// Which values of a pixel this layer holds.
    part: Part,
    /// The first failure of the source: blocks cannot fail, so a failed
    /// read is kept here and the encode reports it at the end.
    failure: &'a Mutex<Option<OutputError>>,
}

/// The band a [`BandWriter`] is reading from, converted to its layer's values.
struct Converted {
    /// First image row of the band.
    first: usize,
    /// Rows in the band.
    rows: usize,
    /// Per channel (file order), the band's values, row-major.
    channels: Vec<Vec<f32>>,
}

impl<'s, 'a: 's> WritableChannels<'s> for BandChannels<'a> {
    fn infer_channel_list(&self) -> ChannelList {
        ChannelList::new(
            self.part
                .names()
                .iter()
                .map(|n| ChannelDescription::named(*n, SampleType::F32))
                .collect(),
        )
    }

    fn infer_level_modes(&self) -> (LevelMode, RoundingMode) {
        (LevelMode::Singular, RoundingMode::Down)
    }

    type Writer = BandWriter<'s>;

    fn create_writer(&'s self, _: &Header) -> BandWriter<'s> {
        BandWriter {
            channels: self,
            band: Mutex::new(None),
        }
    }
}

/// Hands the encoder its blocks from the current band, reading the next
/// band when a block starts below it (the blocks of a layer come top to
/// bottom, so each band is read once per layer).
struct BandWriter<'a> {
    /// The layer it writes.
    channels: &'a BandChannels<'a>,
    /// The band read last.
    band: Mutex<Option<Converted>>,
}

impl BandWriter<'_> {
    fn load(&self, y: usize) -> Result<Converted, OutputError> {
        let (first, sums) = self.channels.source.band(y as u32)?;
        let (width, rows) = (sums.rect().width() as usize, sums.rect().height() as usize);
        let (first, n) = (first as usize, self.channels.part.names().len());
        if !(first..first + rows).contains(&y) || width != self.channels.source.size().0 as usize {
            return Err(OutputError::Source(format!(
                "asked for row {y}, got a band of rows {first}..{} and width {width}",
                first + rows
            )));
        }
        let mut channels = vec![Vec::with_capacity(width * rows); n];
        for p in sums.pixels() {
            self.channels.part.values(p, &mut channels);
        }
        Ok(Converted {
            first,
            rows,
            channels,
        })
    }
}

impl ChannelsWriter for BandWriter<'_> {
    fn extract_uncompressed_block(&self, header: &Header, block: BlockIndex) -> Vec<u8> {
        let mut band = self.band.lock().unwrap_or_else(|e| e.into_inner());
        let width = header.layer_size.width();
        UncompressedBlock::collect_block_data_from_lines(&header.channels, block, |line| {
            let (x, y) = (line.location.position.x(), line.location.position.y());
            let n = line.location.sample_count;
            if band
                .as_ref()
                .is_none_or(|b| !(b.first..b.first + b.rows).contains(&y))
            {
                *band = match self.load(y) {
                    Ok(b) => Some(b),
                    Err(e) => {
                        let mut failure = self
                            .channels
                            .failure
                            .lock()
                            .unwrap_or_else(|e| e.into_inner());
                        failure.get_or_insert(e);
                        None
                    }
                };
            }
            // A failed read leaves the line zero; the encode reports it.
            if let Some(b) = band.as_ref() {
                let start = (y - b.first) * width + x;
                let values = &b.channels[line.location.channel][start..start + n];
                line.write_samples_from_slice(values)
                    .expect("a line holds its samples");
            }
        })
    }
}

/// The first pass's output: counts bytes and keeps those written over
/// bytes already written (the offset table, filled in at the end).
#[derive(Default)]
struct Sizing {
    /// Where the next byte goes.
    pos: u64,
    /// One past the last byte ever written: the file's length.
    end: u64,
    /// (offset, bytes) written below `end`.
    rewrites: Vec<(u64, Vec<u8>)>,
}

impl Write for Sizing {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        if self.pos < self.end {
            let over = buf.len().min((self.end - self.pos) as usize);
            self.rewrites.push((self.pos, buf[..over].to_vec()));
        }
        self.pos += buf.len() as u64;
        self.end = self.end.max(self.pos);
        Ok(buf.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

impl Seek for Sizing {
    fn seek(&mut self, to: SeekFrom) -> std::io::Result<u64> {
        self.pos = seek_target(self.pos, self.end, to)?;
        Ok(self.pos)
    }
}

/// The second pass's output: sends each byte the first time it is
/// written, with the first pass's rewrites laid over it, and drops the
/// rewrites themselves when the encoder makes them.
struct Patched<'a> {
    /// Where the next byte goes.
    pos: u64,
    /// Bytes sent so far (everything below is final).
    sent: u64,
    /// The first pass's rewrites.
    rewrites: &'a [(u64, Vec<u8>)],
    /// Where the bytes go.
    sink: &'a mut dyn FnMut(&[u8]) -> std::io::Result<()>,
    /// The sink's failure, told apart from the encoder's own.
    failed: Option<std::io::Error>,
}

impl Write for Patched<'_> {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let (start, end) = (self.pos, self.pos + buf.len() as u64);
        if end > self.sent {
            if start > self.sent {
                return Err(std::io::Error::other(
                    "the encoder skipped bytes it never wrote",
                ));
            }
            let mut fresh = buf[(self.sent - start) as usize..].to_vec();
            let base = self.sent;
            for (at, bytes) in self.rewrites {
                let (lo, hi) = (*at.max(&base), (at + bytes.len() as u64).min(end));
                if lo < hi {
                    fresh[(lo - base) as usize..(hi - base) as usize]
                        .copy_from_slice(&bytes[(lo - at) as usize..(hi - at) as usize]);
                }
            }
            if let Err(e) = (self.sink)(&fresh) {
                let kind = e.kind();
                self.failed = Some(e);
                return Err(std::io::Error::new(kind, "the sink failed"));
            }
            self.sent = end;
        }
        self.pos = end;
        Ok(buf.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

impl Seek for Patched<'_> {
    fn seek(&mut self, to: SeekFrom) -> std::io::Result<u64> {
        self.pos = seek_target(self.pos, self.sent, to)?;
        Ok(self.pos)
    }
}

fn seek_target(pos: u64, end: u64, to: SeekFrom) -> std::io::Result<u64> {
    let target = match to {
        SeekFrom::Start(p) => Some(p),
        SeekFrom::Current(d) => pos.checked_add_signed(d),
        SeekFrom::End(d) => end.checked_add_signed(d),
    };
    target.ok_or_else(|| std::io::Error::other("seek before the start of the file"))
}

/// Writes [`encode`]'s bytes to `path`.
pub fn write(
    path: &std::path::Path,
    sums: &TileSums,
    meta: &ExrMetadata,
) -> Result<(), OutputError> {
    let bytes = encode(sums, meta)?;
    std::fs::write(path, bytes).map_err(|source| OutputError::Io {
        path: path.display().to_string(),
        source,
    })
}

/// Reads an EXR written by [`encode`] (or any EXR whose first part has R, G, B).
pub fn decode(bytes: &[u8]) -> Result<ExrImage, OutputError> {
    let image = read()
        .no_deep_data()
        .largest_resolution_level()
        .all_channels()
        .all_layers()
        .all_attributes()
        .from_buffered(Cursor::new(bytes))
        .map_err(|e| OutputError::Exr(e.to_string()))?;
    let first = image
        .layer_data
        .first()
        .ok_or_else(|| OutputError::Exr("file has no layers".into()))?;
    let channel = |layer: &Layer<AnyChannels<FlatSamples>>, name: &str| -> Option<Vec<f32>> {
        layer
            .channel_data
            .list
            .iter()
            .find(|c| c.name.eq(name))
            .map(|c| c.sample_data.values_as_f32().collect())
    };
    let (width, height) = (first.size.0, first.size.1);
    let missing = |c: &str| OutputError::Exr(format!("first part has no `{c}` channel"));
    let r = channel(first, "R").ok_or_else(|| missing("R"))?;
    let g = channel(first, "G").ok_or_else(|| missing("G"))?;
    let b = channel(first, "B").ok_or_else(|| missing("B"))?;
    let rgb = (0..width * height)
        .flat_map(|i| [r[i], g[i], b[i]])
        .collect();
    let noise = image
        .layer_data
        .iter()
        .find(|l| l.attributes.layer_name == Some(Text::from("noise")));
    let mut attributes = BTreeMap::new();
    for (k, v) in &first.attributes.other {
        match v {
            AttributeValue::TextVector(entries) if k.eq(SETTINGS_ATTRIBUTE) => {
                for e in entries {
                    let e = e.to_string();
                    if let Some((key, value)) = e.split_once('=') {
                        attributes.insert(key.to_string(), value.to_string());
                    }
                }
            }
            AttributeValue::Text(t) => {
                attributes.insert(k.to_string(), t.to_string());
            }
            other => {
                attributes.insert(k.to_string(), format!("{other:?}"));
            }
        }
    }
    Ok(ExrImage {
        width,
        height,
        rgb,
        variance: noise.and_then(|l| channel(l, "variance")),
        samples: noise.and_then(|l| channel(l, "samples")),
        attributes,
    })
}

/// Reads an EXR file.
pub fn read_file(path: &std::path::Path) -> Result<ExrImage, OutputError> {
    let bytes = std::fs::read(path).map_err(|source| OutputError::Io {
        path: path.display().to_string(),
        source,
    })?;
    decode(&bytes)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::accum::{SampleRange, TileRect};
    use crate::render::render_tile;
    use crate::scene::{Scene, SceneDesc};
    use crate::settings::RenderSettings;

    #[test]
    fn exr_round_trips_beauty_bits_noise_and_metadata() {
        let scene = Scene::build(&SceneDesc::builtin("cornell-box").unwrap()).unwrap();
        let settings = RenderSettings::new(16, 12);
        let sums = render_tile(
            &scene,
            &settings,
            TileRect::full(16, 12).unwrap(),
            SampleRange::new(0, 4).unwrap(),
        );
        let meta = ExrMetadata {
            spp: 4,
            seed: 0,
            integrator: "path".into(),
            max_depth: 8,
            scene_hash: "abc".into(),
            renderers: vec![crate::RENDERER.to_string()],
        };
        let back = decode(&encode(&sums, &meta).unwrap()).unwrap();
        assert_eq!((back.width, back.height), (16, 12));
        let want: Vec<u32> = sums.mean_rgb().iter().map(|v| v.to_bits()).collect();
        let got: Vec<u32> = back.rgb.iter().map(|v| v.to_bits()).collect();
        assert_eq!(want, got);
        assert!(back.samples.unwrap().iter().all(|&s| s == 4.0));
        assert_eq!(back.variance.unwrap().len(), 16 * 12);
        assert_eq!(back.attributes["integrator"], "path");
        assert_eq!(back.attributes["spp"], "4");
        assert_eq!(back.attributes["sceneHash"], "abc");
        assert_eq!(back.attributes["renderers"], crate::RENDERER);
        assert_eq!(
            encode(&sums, &meta).unwrap(),
            encode(&sums, &meta).unwrap(),
            "same image, same bytes"
        );
    }

    /// The encoder as it was before it read bands: whole-image channel
    /// vectors handed to the exr crate. The band encoder must give its bytes.
    fn encode_whole(sums: &TileSums, meta: &ExrMetadata) -> Vec<u8> {
        let rect = sums.rect();
        let size = (rect.width() as usize, rect.height() as usize);
        let (mut r, mut g, mut b, mut variance, mut samples) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for p in sums.pixels() {
            let m = p.mean();
            r.push(m[0]);
            g.push(m[1]);
            b.push(m[2]);
            let se = p.standard_error();
            variance.push((se * se) as f32);
            samples.push(p.count as f32);
        }
        let mut beauty_attrs = LayerAttributes::named("beauty");
        beauty_attrs.software_name = Some(Text::from("farm-core"));
        let mut settings = vec![
            format!("spp={}", meta.spp),
            format!("seed={}", meta.seed),
            format!("integrator={}", meta.integrator),
            format!("maxDepth={}", meta.max_depth),
            format!("sceneHash={}", meta.scene_hash),
        ];
        if !meta.renderers.is_empty() {
            settings.push(format!("renderers={}", meta.renderers.join("; ")));
        }
        beauty_attrs.other.insert(
            Text::from(SETTINGS_ATTRIBUTE),
            AttributeValue::TextVector(settings.iter().map(|s| Text::from(s.as_str())).collect()),
        );
        let beauty = Layer::new(
            size,
            beauty_attrs,
            Encoding::SMALL_LOSSLESS,
            AnyChannels::sort(SmallVec::from_vec(vec![
                AnyChannel::new("R", FlatSamples::F32(r)),
                AnyChannel::new("G", FlatSamples::F32(g)),
                AnyChannel::new("B", FlatSamples::F32(b)),
            ])),
        );
        let noise = Layer::new(
            size,
            LayerAttributes::named("noise"),
            Encoding::SMALL_LOSSLESS,
            AnyChannels::sort(SmallVec::from_vec(vec![
                AnyChannel::new("variance", FlatSamples::F32(variance)),
                AnyChannel::new("samples", FlatSamples::F32(samples)),
            ])),
        );
        let image = Image::from_layers(
            ImageAttributes::new(IntegerBounds::from_dimensions(size)),
            vec![beauty, noise],
        );
        let mut out = Cursor::new(Vec::new());
        image.write().to_buffered(&mut out).unwrap();
        out.into_inner()
    }

    fn rendered(width: u32, height: u32, spp: u32) -> TileSums {
        let scene = Scene::build(&SceneDesc::builtin("cornell-box").unwrap()).unwrap();
        let mut settings = RenderSettings::new(width, height);
        settings.max_depth = 3;
        render_tile(
            &scene,
            &settings,
            TileRect::full(width, height).unwrap(),
            SampleRange::new(0, spp).unwrap(),
        )
    }

    fn meta() -> ExrMetadata {
        ExrMetadata {
            spp: 2,
            seed: 0,
            integrator: "path".into(),
            max_depth: 3,
            scene_hash: "abc".into(),
            renderers: vec![crate::RENDERER.to_string()],
        }
    }

    /// Bands of 24 rows: not a multiple of the 16-line blocks, so blocks
    /// straddle bands.
    struct Rows24<'a>(&'a TileSums);

    impl Bands for Rows24<'_> {
        fn size(&self) -> (u32, u32) {
            self.0.size()
        }

        fn band(&self, y: u32) -> Result<(u32, TileSums), OutputError> {
            let r = self.0.rect();
            let first = y - y % 24;
            let rows = 24.min(r.height() - first);
            let rect = TileRect::new(0, first, r.width(), rows).unwrap();
            Ok((first, self.0.crop(rect).unwrap()))
        }
    }

    #[test]
    fn band_encoding_gives_the_bytes_of_whole_image_encoding() {
        // 200 rows: bands of 64 end mid-block, the last block is short.
        for (w, h) in [(1, 1), (37, 200), (96, 16), (130, 71)] {
            let sums = rendered(w, h, 2);
            let want = encode_whole(&sums, &meta());
            assert_eq!(encode(&sums, &meta()).unwrap(), want, "{w}x{h}");
            let mut out = Cursor::new(Vec::new());
            encode_to(&Rows24(&sums), &meta(), &mut out).unwrap();
            assert_eq!(out.into_inner(), want, "{w}x{h} in bands of 24 rows");
        }
    }

    #[test]
    fn streaming_in_two_passes_gives_the_same_bytes_in_order() {
        let sums = rendered(130, 71, 2);
        let want = encode(&sums, &meta()).unwrap();
        let prepared = prepare(&Rows24(&sums), &meta()).unwrap();
        assert_eq!(prepared.len, want.len() as u64);
        let mut got = Vec::new();
        let mut pieces = 0;
        stream(&Rows24(&sums), &meta(), &prepared, &mut |bytes| {
            pieces += 1;
            got.extend_from_slice(bytes);
            Ok(())
        })
        .unwrap();
        assert_eq!(got, want);
        assert!(pieces > 1, "the bytes come in pieces, not as one file");
    }

    #[test]
    fn a_failing_source_or_sink_fails_the_encode() {
        struct Broken;
        impl Bands for Broken {
            fn size(&self) -> (u32, u32) {
                (8, 40)
            }
            fn band(&self, y: u32) -> Result<(u32, TileSums), OutputError> {
                Err(OutputError::Source(format!("row {y} unreadable")))
            }
        }
        let err = encode_to(&Broken, &meta(), Cursor::new(Vec::new())).unwrap_err();
        assert!(
            matches!(err, OutputError::Source(ref m) if m.contains("row 0")),
            "{err}"
        );
        let sums = rendered(8, 40, 1);
        let prepared = prepare(&sums, &meta()).unwrap();
        let err = stream(&sums, &meta(), &prepared, &mut |_| {
            Err(std::io::Error::new(
                std::io::ErrorKind::BrokenPipe,
                "hung up",
            ))
        })
        .unwrap_err();
        assert!(matches!(err, OutputError::Sink(_)), "{err}");
    }
}
