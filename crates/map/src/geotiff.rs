//! A single-band float32 GeoTIFF writer: tiled (256 x 256), Deflate-compressed, with ModelPixelScale,
//! ModelTiepoint, GeoKeyDirectory and GDAL_NODATA (as ASCII text, as GDAL reads it).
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

/// The bytes of a GeoTIFF of `values` (row-major, row 0 north, `NaN` written as [`NODATA`]).
pub fn geotiff_bytes(width: u32, height: u32, values: &[f32], geo: &GeoReference) -> Vec<u8> {
    assert_eq!(values.len(), width as usize * height as usize, "raster buffer does not match its size");
    let tiles_x = width.div_ceil(TILE_PX);
    let tiles_y = height.div_ceil(TILE_PX);
    let mut out = b"II*\0\0\0\0\0".to_vec();
    let mut offsets = Vec::new();
    let mut counts = Vec::new();
    let mut raw = Vec::with_capacity((TILE_PX * TILE_PX * 4) as usize);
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
            let compressed = enc.finish().expect("writing to a Vec cannot fail");
            offsets.push(out.len() as u32);
            counts.push(compressed.len() as u32);
            out.extend_from_slice(&compressed);
        }
    }
    if out.len() % 2 == 1 {
        out.push(0);
    }
    let entries = vec![
        longs(256, &[width]),
        longs(257, &[height]),
        shorts(258, &[32]),      // BitsPerSample
        shorts(259, &[8]),       // Compression = Deflate (zlib)
        shorts(262, &[1]),       // PhotometricInterpretation = BlackIsZero
        shorts(277, &[1]),       // SamplesPerPixel
        shorts(284, &[1]),       // PlanarConfiguration = contiguous
        longs(322, &[TILE_PX]),  // TileWidth
        longs(323, &[TILE_PX]),  // TileLength
        longs(324, &offsets),    // TileOffsets
        longs(325, &counts),     // TileByteCounts
        shorts(339, &[3]),       // SampleFormat = IEEE float
        doubles(33550, &[geo.resolution_m, geo.resolution_m, 0.0]),
        doubles(33922, &[0.0, 0.0, 0.0, geo.min_x, geo.max_y, 0.0]),
        shorts(34735, &geo_keys(geo.epsg)),
        ascii(42113, &format!("{NODATA}")),
    ];
    let ifd_offset = out.len() as u32;
    out[4..8].copy_from_slice(&ifd_offset.to_le_bytes());
    let ifd_len = 2 + 12 * entries.len() + 4;
    let mut extra_offset = ifd_offset as usize + ifd_len;
    let mut extra = Vec::new();
    out.extend_from_slice(&(entries.len() as u16).to_le_bytes());
    for e in &entries {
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
            extra_offset = ifd_offset as usize + ifd_len + extra.len();
        }
    }
    out.extend_from_slice(&0u32.to_le_bytes());
    out.extend_from_slice(&extra);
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
