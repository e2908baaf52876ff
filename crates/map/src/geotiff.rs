//! A single-band float32 GeoTIFF writer: tiled (256 x 256), Deflate-compressed, with ModelPixelScale,
//! ModelTiepoint, GeoKeyDirectory and GDAL_NODATA (as ASCII text, as GDAL reads it), optionally with
//! internal overviews in the cloud-optimised layout (every IFD first, tiles smallest level first).
//!
//! Written here rather than through the `tiff` crate because its encoder (0.11) writes strips only, and
//! photogrammetry tools expect tiled DSMs; the tile data are compressed by `flate2`. The file is classic
//! little-endian TIFF 6.0 with the GeoTIFF 1.1 keys; an independent reader (tifffile / GDAL) checks it
//! in the workspace tests.

use std::io::Write;

/// Tile side, pixels (a multiple of 16, as TIFF requires).
pub const TILE_PX: u32 = 256;

/// Nodata value of every raster the map writes.
pub const NODATA: f32 = -9999.0;

/// Where a north-up raster lies: its north-west corner and cell size, and the CRS if one is known.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GeoReference {
    /// West edge, metres.
    pub min_x: f64,
    /// North edge, metres.
    pub max_y: f64,
    /// Cell size, metres.
    pub resolution_m: f64,
    /// EPSG code of a projected CRS; `None` writes the user-defined (local) projected CRS 32767.
    pub epsg: Option<u16>,
}

const SHORT: u16 = 3;
const LONG: u16 = 4;
const ASCII: u16 = 2;
const DOUBLE: u16 = 12;

struct Entry {
    tag: u16,
    kind: u16,
    count: u32,
    bytes: Vec<u8>,
}

fn shorts(tag: u16, v: &[u16]) -> Entry {
    Entry { tag, kind: SHORT, count: v.len() as u32, bytes: v.iter().flat_map(|x| x.to_le_bytes()).collect() }
}

fn longs(tag: u16, v: &[u32]) -> Entry {
    Entry { tag, kind: LONG, count: v.len() as u32, bytes: v.iter().flat_map(|x| x.to_le_bytes()).collect() }
}

fn doubles(tag: u16, v: &[f64]) -> Entry {
    Entry { tag, kind: DOUBLE, count: v.len() as u32, bytes: v.iter().flat_map(|x| x.to_le_bytes()).collect() }
}

fn ascii(tag: u16, s: &str) -> Entry {
    let mut bytes = s.as_bytes().to_vec();
    bytes.push(0);
    Entry { tag, kind: ASCII, count: bytes.len() as u32, bytes }
}

/// The GeoKeyDirectory: version 1.1.0, projected model, pixel-is-area. With an EPSG code the
/// projected CRS is that code alone (units and datum come with it); without one it is the
/// user-defined projected CRS 32767 in metres, which GIS tools read as a local frame. No vertical key is
/// written: a VerticalUnitsGeoKey without a vertical datum made GDAL read a compound CRS whose
/// `to_epsg()` is None.
pub fn geo_keys(epsg: Option<u16>) -> Vec<u16> {
    let mut keys: Vec<[u16; 4]> = vec![
        [1024, 0, 1, 1], // GTModelTypeGeoKey = ModelTypeProjected
        [1025, 0, 1, 1], // GTRasterTypeGeoKey = RasterPixelIsArea
    ];
    match epsg {
        Some(code) => keys.push([3072, 0, 1, code]), // ProjectedCRSGeoKey
        None => {
            keys.push([3072, 0, 1, 32767]); // ProjectedCRSGeoKey = user-defined
            keys.push([3076, 0, 1, 9001]); // ProjLinearUnitsGeoKey = metre
        }
    }
    let mut out = vec![1, 1, 1, keys.len() as u16];
    out.extend(keys.iter().flatten());
    out
}

/// The bytes of a GeoTIFF of `values` (row-major, row 0 north, `NaN` written as [`NODATA`]), laid out
/// as a cloud-optimised GeoTIFF without overviews (IFD first, then the tiles).
pub fn geotiff_bytes(width: u32, height: u32, values: &[f32], geo: &GeoReference) -> Vec<u8> {
    tiff_bytes(width, height, values, geo, false)
}

/// The bytes of a cloud-optimised GeoTIFF: the full-resolution image and internal overviews (each
/// half the size of the one before, the mean of the valid cells of each 2 x 2 block, down to one
/// tile), every IFD at the start of the file, then the tiles from the smallest overview to the full
/// resolution, as GDAL's COG layout rules ask, so a reader fetches the header and one level with a
/// few range requests.
pub fn cog_bytes(width: u32, height: u32, values: &[f32], geo: &GeoReference) -> Vec<u8> {
    tiff_bytes(width, height, values, geo, true)
}

/// The 2 x 2 reduction of a raster: the mean of each block's valid cells (NaN where none is valid).
pub fn reduce_by_two(width: u32, height: u32, values: &[f32]) -> (u32, u32, Vec<f32>) {
    let (w2, h2) = (width.div_ceil(2), height.div_ceil(2));
    let mut out = Vec::with_capacity(w2 as usize * h2 as usize);
    for r in 0..h2 {
        for c in 0..w2 {
            let (mut sum, mut n) = (0.0f64, 0u32);
            for (rr, cc) in [(2 * r, 2 * c), (2 * r, 2 * c + 1), (2 * r + 1, 2 * c), (2 * r + 1, 2 * c + 1)] {
                if rr < height && cc < width {
                    let v = values[(rr * width + cc) as usize];
                    if !v.is_nan() {
                        sum += v as f64;
                        n += 1;
                    }
                }
            }
            out.push(if n == 0 { f32::NAN } else { (sum / n as f64) as f32 });
        }
    }
    (w2, h2, out)
}

/// The Deflate-compressed tiles of one level, row by row of tiles.
fn compressed_tiles(width: u32, height: u32, values: &[f32]) -> Vec<Vec<u8>> {
    let tiles_x = width.div_ceil(TILE_PX);
    let tiles_y = height.div_ceil(TILE_PX);
    let mut raw = Vec::with_capacity((TILE_PX * TILE_PX * 4) as usize);
    let mut tiles = Vec::with_capacity((tiles_x * tiles_y) as usize);
    for ty in 0..tiles_y {
        for tx in 0..tiles_x {
            raw.clear();
            for r in 0..TILE_PX {
                for c in 0..TILE_PX {
                    let (row, col) = (ty * TILE_PX + r, tx * TILE_PX + c);
                    let v = if row < height && col < width { values[(row * width + col) as usize] } else { NODATA };
                    let v = if v.is_nan() { NODATA } else { v };
                    raw.extend_from_slice(&v.to_le_bytes());
                }
            }
            let mut enc = flate2::write::ZlibEncoder::new(Vec::new(), flate2::Compression::new(6));
            enc.write_all(&raw).expect("writing to a Vec cannot fail");
            tiles.push(enc.finish().expect("writing to a Vec cannot fail"));
        }
    }
    tiles
}

/// The IFD entries of one level (tags ascending, as TIFF requires).
fn level_entries(width: u32, height: u32, overview: bool, geo: &GeoReference, offsets: &[u32], counts: &[u32]) -> Vec<Entry> {
    let mut e = Vec::new();
    if overview {
        e.push(longs(254, &[1])); // NewSubfileType = reduced-resolution image
    }
    e.extend([
        longs(256, &[width]),
        longs(257, &[height]),
        shorts(258, &[32]),     // BitsPerSample
        shorts(259, &[8]),      // Compression = Deflate (zlib)
        shorts(262, &[1]),      // PhotometricInterpretation = BlackIsZero
        shorts(277, &[1]),      // SamplesPerPixel
        shorts(284, &[1]),      // PlanarConfiguration = contiguous
        longs(322, &[TILE_PX]), // TileWidth
        longs(323, &[TILE_PX]), // TileLength
        longs(324, offsets),    // TileOffsets
        longs(325, counts),     // TileByteCounts
        shorts(339, &[3]),      // SampleFormat = IEEE float
    ]);
    if !overview {
        e.push(doubles(33550, &[geo.resolution_m, geo.resolution_m, 0.0]));
        e.push(doubles(33922, &[0.0, 0.0, 0.0, geo.min_x, geo.max_y, 0.0]));
        e.push(shorts(34735, &geo_keys(geo.epsg)));
    }
    e.push(ascii(42113, &format!("{NODATA}")));
    e
}

/// Bytes an IFD takes with the values that do not fit in its entries (each padded to even length).
fn ifd_len(entries: &[Entry]) -> usize {
    2 + 12 * entries.len() + 4 + entries.iter().filter(|e| e.bytes.len() > 4).map(|e| e.bytes.len() + e.bytes.len() % 2).sum::<usize>()
}

/// Appends one IFD at `out.len()` (which must be even), its out-of-line values right after it.
fn write_ifd(out: &mut Vec<u8>, entries: &[Entry], next_ifd: u32) {
    let ifd_offset = out.len();
    let mut extra_offset = ifd_offset + 2 + 12 * entries.len() + 4;
    let mut extra = Vec::new();
    out.extend_from_slice(&(entries.len() as u16).to_le_bytes());
    for e in entries {
        out.extend_from_slice(&e.tag.to_le_bytes());
        out.extend_from_slice(&e.kind.to_le_bytes());
        out.extend_from_slice(&e.count.to_le_bytes());
        if e.bytes.len() <= 4 {
            let mut v = e.bytes.clone();
            v.resize(4, 0);
            out.extend_from_slice(&v);
        } else {
            out.extend_from_slice(&(extra_offset as u32).to_le_bytes());
            extra.extend_from_slice(&e.bytes);
            if extra.len() % 2 == 1 {
                extra.push(0);
            }
            extra_offset = ifd_offset + 2 + 12 * entries.len() + 4 + extra.len();
        }
    }
    out.extend_from_slice(&next_ifd.to_le_bytes());
    out.extend_from_slice(&extra);
}

fn tiff_bytes(width: u32, height: u32, values: &[f32], geo: &GeoReference, overviews: bool) -> Vec<u8> {
    assert_eq!(values.len(), width as usize * height as usize, "raster buffer does not match its size");
    // Levels: the full resolution, then halvings while a level spans more than one tile.
    let mut levels = vec![(width, height, compressed_tiles(width, height, values))];
    if overviews {
        let (mut w, mut h, mut v) = (width, height, values.to_vec());
        while w > TILE_PX || h > TILE_PX {
            (w, h, v) = reduce_by_two(w, h, &v);
            levels.push((w, h, compressed_tiles(w, h, &v)));
        }
    }
    // IFD sizes do not depend on the offsets' values, so lay out with zeros first.
    let entries_with = |k: usize, offsets: &[u32], counts: &[u32]| {
        let (w, h, _) = &levels[k];
        level_entries(*w, *h, k > 0, geo, offsets, counts)
    };
    let mut ifd_offsets = Vec::new();
    let mut at = 8usize;
    for (k, (_, _, tiles)) in levels.iter().enumerate() {
        ifd_offsets.push(at);
        let zeros = vec![0u32; tiles.len()];
        at += ifd_len(&entries_with(k, &zeros, &zeros));
    }
    // Tile data: smallest overview first, the full resolution last.
    let mut tile_offsets: Vec<Vec<u32>> = vec![Vec::new(); levels.len()];
    for k in (0..levels.len()).rev() {
        for t in &levels[k].2 {
            tile_offsets[k].push(at as u32);
            at += t.len();
        }
    }
    let mut out = Vec::with_capacity(at);
    out.extend_from_slice(b"II*\0");
    out.extend_from_slice(&(ifd_offsets[0] as u32).to_le_bytes());
    for k in 0..levels.len() {
        debug_assert_eq!(out.len(), ifd_offsets[k]);
        let counts: Vec<u32> = levels[k].2.iter().map(|t| t.len() as u32).collect();
        let next = ifd_offsets.get(k + 1).copied().unwrap_or(0) as u32;
        write_ifd(&mut out, &entries_with(k, &tile_offsets[k], &counts), next);
    }
    for k in (0..levels.len()).rev() {
        for t in &levels[k].2 {
            out.extend_from_slice(t);
        }
    }
    debug_assert_eq!(out.len(), at);
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Read;

    fn u16_at(b: &[u8], i: usize) -> u16 {
        u16::from_le_bytes([b[i], b[i + 1]])
    }
    fn u32_at(b: &[u8], i: usize) -> u32 {
        u32::from_le_bytes([b[i], b[i + 1], b[i + 2], b[i + 3]])
    }

    /// (tag, type, count, value-or-offset) of every IFD entry.
    fn entries(b: &[u8]) -> Vec<(u16, u16, u32, u32)> {
        let ifd = u32_at(b, 4) as usize;
        let n = u16_at(b, ifd) as usize;
        (0..n).map(|i| ifd + 2 + 12 * i).map(|e| (u16_at(b, e), u16_at(b, e + 2), u32_at(b, e + 4), u32_at(b, e + 8))).collect()
    }

    #[test]
    fn tags_are_sorted_and_tiles_decompress_to_the_values() {
        // 300 x 2: two tiles across, the second padded with nodata.
        let values: Vec<f32> = (0..600).map(|i| if i == 5 { f32::NAN } else { i as f32 * 0.5 }).collect();
        let geo = GeoReference { min_x: 100.0, max_y: 200.0, resolution_m: 0.5, epsg: None };
        let b = geotiff_bytes(300, 2, &values, &geo);
        assert_eq!(&b[..4], b"II*\0");
        let e = entries(&b);
        let tags: Vec<u16> = e.iter().map(|x| x.0).collect();
        assert!(tags.windows(2).all(|w| w[0] < w[1]), "{tags:?}");
        let get = |t: u16| *e.iter().find(|x| x.0 == t).unwrap();
        assert_eq!(get(256).3, 300);
        assert_eq!(get(259).3, 8);
        let (offsets, counts) = (get(324), get(325));
        assert_eq!(offsets.2, 2);
        let tile = |i: usize| {
            let off = u32_at(&b, offsets.3 as usize + 4 * i) as usize;
            let len = u32_at(&b, counts.3 as usize + 4 * i) as usize;
            let mut raw = Vec::new();
            flate2::read::ZlibDecoder::new(&b[off..off + len]).read_to_end(&mut raw).unwrap();
            raw.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect::<Vec<_>>()
        };
        let (t0, t1) = (tile(0), tile(1));
        assert_eq!(t0.len(), 256 * 256);
        assert_eq!(t0[1], 0.5);
        assert_eq!(t0[5], NODATA);
        assert_eq!(t0[256 + 3], (300 + 3) as f32 * 0.5);
        assert_eq!(t1[0], 256.0 * 0.5);
        assert_eq!(t1[44], NODATA); // column 300 is padding
        assert_eq!(t0[2 * 256], NODATA); // row 2 is padding
        // Nodata as text, tiepoint at the north-west corner.
        let nd = get(42113);
        assert_eq!(&b[nd.3 as usize..nd.3 as usize + nd.2 as usize], b"-9999\0");
        let tp = get(33922).3 as usize;
        let d = |i: usize| f64::from_le_bytes(b[tp + 8 * i..tp + 8 * i + 8].try_into().unwrap());
        assert_eq!([d(3), d(4)], [100.0, 200.0]);
        assert_eq!(geo_keys(Some(32633)), [1, 1, 1, 3, 1024, 0, 1, 1, 1025, 0, 1, 1, 3072, 0, 1, 32633]);
        assert_eq!(geo_keys(None)[4 + 2 * 4 + 3], 32767);
    }
}
