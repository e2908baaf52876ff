//! The dataset layout: what the writer writes the reader reads, and bad input gives typed errors that
//! name the file.

use std::path::Path;

use terramesh_data::image_io::{read_depth_png, write_depth_png};
use terramesh_data::layout::{Dataset, Sequence, sparse_dir_name};
use terramesh_data::{DataError, DepthImage, RgbImage, SparseDepthImage, SparsePoint};
use terramesh_mesh::glam::{DMat3, DVec3};
use terramesh_mesh::{Camera, CamsFile, Pose};

fn camera() -> Camera {
    Camera::new(160.0, 160.0, 16.0, 12.0, 32, 24).unwrap()
}

fn pose() -> Pose {
    Pose::new(DMat3::from_axis_angle(DVec3::new(0.3, -1.0, 0.2).normalize(), 0.4), DVec3::new(10.5, -3.25, 480.0)).unwrap()
}

fn image(w: u32, h: u32) -> RgbImage {
    RgbImage::new(w, h, (0..w * h).map(|i| [(i % 251) as u8, (i * 7 % 256) as u8, (i / 3 % 256) as u8]).collect()).unwrap()
}

fn depth(w: u32, h: u32) -> DepthImage {
    // Multiples of 1/64 m survive the 16-bit encoding exactly; one pixel without depth.
    let v = (0..w * h).map(|i| if i == 5 { 0.0 } else { 450.0 + (i % 97) as f64 / 64.0 }).collect();
    DepthImage::new(w, h, v).unwrap()
}

fn sparse(w: u32, h: u32) -> SparseDepthImage {
    let pts = vec![
        SparsePoint { row: 0, col: 0, depth_m: 451.25 },
        SparsePoint { row: 23, col: 31, depth_m: 1023.984375 },
        SparsePoint { row: 7, col: 3, depth_m: 1.0 / 64.0 },
    ];
    SparseDepthImage::from_points(w, h, pts).unwrap()
}

fn write_sequence(root: &Path) -> Sequence {
    let seq = Sequence::create(root, "train", "000_test", 64.0).unwrap();
    for id in ["0000", "0001"] {
        seq.write_cams(id, &CamsFile { camera: camera(), world_from_camera: pose() }).unwrap();
        seq.write_image(id, &image(32, 24)).unwrap();
        seq.write_depth(id, &depth(32, 24)).unwrap();
        for n in [500, 1000] {
            seq.write_sparse(id, n, true, &sparse(32, 24)).unwrap();
            seq.write_sparse(id, n, false, &sparse(32, 24)).unwrap();
        }
    }
    seq
}

#[test]
fn reader_reads_what_the_writer_wrote() {
    let dir = tempfile::tempdir().unwrap();
    write_sequence(dir.path());
    // A second split, and a hidden work folder that must be ignored.
    Sequence::create(dir.path(), "test", "001_other", 64.0).unwrap().write_image("0000", &image(32, 24)).unwrap();
    std::fs::create_dir_all(dir.path().join(".work/train/x")).unwrap();

    let ds = Dataset::open(dir.path(), 64.0).unwrap();
    assert_eq!(ds.splits().unwrap(), vec!["train", "test"]);
    let seqs = ds.sequences("train").unwrap();
    assert_eq!(seqs.len(), 1);
    let seq = &seqs[0];
    assert_eq!((seq.split(), seq.name()), ("train", "000_test"));
    assert_eq!(seq.frame_ids().unwrap(), vec!["0000", "0001"]);
    assert_eq!(seq.sparse_counts(true).unwrap(), vec![500, 1000]);
    assert_eq!(seq.sparse_counts(false).unwrap(), vec![500, 1000]);
    assert_eq!(ds.all_sequences().unwrap().len(), 2);

    let s = seq.sample("0001", 1000, true).unwrap();
    assert_eq!(s.rgb, image(32, 24));
    assert_eq!(s.camera, camera());
    let (a, b) = (s.world_from_camera.to_matrix(), pose().to_matrix());
    assert!(a.abs_diff_eq(b, 1e-12), "{a} vs {b}");
    assert_eq!(s.depth, depth(32, 24));
    assert_eq!(s.sparse, sparse(32, 24));
    assert_eq!((s.n_requested, s.noisy, s.frame_id.as_str()), (1000, true, "0001"));
    let gt = seq.sample("0000", 500, false).unwrap();
    assert_eq!(gt.sparse.len(), 3);
}

#[test]
fn depth_png_round_trip_and_range() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("d.png");
    let d = depth(32, 24);
    write_depth_png(&p, &d, 64.0).unwrap();
    assert_eq!(read_depth_png(&p, 64.0).unwrap(), d);
    // The same file read at SensatUrban's scale gives values 64/100 as large.
    let s = read_depth_png(&p, 100.0).unwrap();
    assert!((s.depth_m[0] - d.depth_m[0] * 0.64).abs() < 1e-9);
    // Beyond 65535 / 64 m, negative or NaN: an error naming the file and the pixel, never a clamp.
    for bad in [1024.0, -3.0, f64::NAN] {
        let mut e = d.clone();
        e.depth_m[7] = bad;
        match write_depth_png(&p, &e, 64.0) {
            Err(DataError::DepthOutOfRange { path, pixel: 7, .. }) => assert_eq!(path, p),
            other => panic!("{bad}: {other:?}"),
        }
    }
    assert!(matches!(write_depth_png(&p, &d, 0.0), Err(DataError::BadDepthScale(_))));
}

#[test]
fn bad_input_is_a_typed_error_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let seq = write_sequence(dir.path());

    // Missing files.
    match seq.sample("0002", 500, true) {
        Err(DataError::Missing { path }) => assert!(path.ends_with("Cams/0002.txt"), "{}", path.display()),
        other => panic!("{other:?}"),
    }
    match seq.sample("0000", 2000, true) {
        Err(DataError::Missing { path }) => assert!(path.ends_with(format!("{}/0000.png", sparse_dir_name(2000, true))), "{}", path.display()),
        other => panic!("{other:?}"),
    }

    // An 8-bit PNG where a 16-bit depth is expected.
    let depth_path = seq.depth_path("0001");
    terramesh_data::image_io::write_rgb_png(&depth_path, &image(32, 24)).unwrap();
    match seq.sample("0001", 500, true) {
        Err(DataError::NotSixteenBitGrey { path, found }) => {
            assert_eq!(path, depth_path);
            assert!(found.contains("Rgb8"), "{found}");
        }
        other => panic!("{other:?}"),
    }
    let msg = seq.read_depth("0001").unwrap_err().to_string();
    assert!(msg.contains("Depths/0001.png") && msg.contains("16-bit"), "{msg}");

    // An image whose size does not match the camera.
    seq.write_image("0000", &image(30, 24)).unwrap();
    match seq.sample("0000", 500, true) {
        Err(DataError::SizeMismatch { path, got_w: 30, want_w: 32, .. }) => assert_eq!(path, seq.image_path("0000")),
        other => panic!("{other:?}"),
    }

    // An unreadable Cams file.
    std::fs::write(seq.cams_path("0001"), "intrinsic\n160 16 12 32\n\nextrinsic\n").unwrap();
    match seq.read_cams("0001") {
        Err(DataError::CamsParse { path, line: 2, message }) => {
            assert_eq!(path, seq.cams_path("0001"));
            assert!(message.contains("f cx cy width height"), "{message}");
        }
        other => panic!("{other:?}"),
    }

    // A file that is not an image at all.
    std::fs::write(seq.sparse_path("0000", 500, false), b"not a png").unwrap();
    match seq.read_sparse("0000", 500, false) {
        Err(DataError::Image { path, .. }) => assert_eq!(path, seq.sparse_path("0000", 500, false)),
        other => panic!("{other:?}"),
    }

    assert!(matches!(Dataset::open(dir.path().join("nope"), 64.0), Err(DataError::Missing { .. })));
    assert!(matches!(Dataset::open(dir.path(), -1.0), Err(DataError::BadDepthScale(_))));
}

/// A PNG whose header declares more pixels than `MAX_IMAGE_PIXELS` is refused from the header, before
/// the decoder allocates for it; one just at a sane size decodes.
#[test]
fn image_headers_over_the_pixel_limit_are_refused_before_decoding() {
    use terramesh_data::image_io::{MAX_IMAGE_PIXELS, parse_depth_png};
    fn png(width: u32, height: u32) -> Vec<u8> {
        // IHDR of a 16-bit grey image, an IDAT holding an empty zlib stream, IEND.
        fn chunk(out: &mut Vec<u8>, kind: &[u8], data: &[u8]) {
            out.extend((data.len() as u32).to_be_bytes());
            let start = out.len();
            out.extend(kind);
            out.extend(data);
            let crc = crc32(&out[start..]);
            out.extend(crc.to_be_bytes());
        }
        fn crc32(bytes: &[u8]) -> u32 {
            let mut c = 0xFFFF_FFFFu32;
            for &b in bytes {
                c ^= u32::from(b);
                for _ in 0..8 {
                    c = if c & 1 != 0 { 0xEDB8_8320 ^ (c >> 1) } else { c >> 1 };
                }
            }
            !c
        }
        let mut out = b"\x89PNG\r\n\x1a\n".to_vec();
        let mut ihdr = Vec::new();
        ihdr.extend(width.to_be_bytes());
        ihdr.extend(height.to_be_bytes());
        ihdr.extend([16, 0, 0, 0, 0]);
        chunk(&mut out, b"IHDR", &ihdr);
        chunk(&mut out, b"IDAT", &[0x78, 0x9c, 0x03, 0x00, 0x00, 0x00, 0x00, 0x01]);
        chunk(&mut out, b"IEND", &[]);
        out
    }
    let path = std::path::Path::new("huge.png");
    let err = parse_depth_png(&png(100_000, 100_000), path, 64.0).unwrap_err();
    assert!(matches!(err, DataError::BadImageSize { width: 100_000, height: 100_000, max_pixels: MAX_IMAGE_PIXELS, .. }), "{err:?}");
    assert_eq!(err.to_string(), "huge.png: image is 100000 x 100000 pixels; readers accept 1 to 67108864 pixels");
    // Within the limit the header passes and the missing data is the decoder's error.
    assert!(matches!(parse_depth_png(&png(8192, 8192), path, 64.0), Err(DataError::Image { .. })));
    // `image_size` reads the header alone: the 8192 x 8192 file without pixel data gives its size, the
    // oversized one the same refusal.
    let dir = tempfile::tempdir().unwrap();
    let (sane, huge) = (dir.path().join("sane.png"), dir.path().join("huge.png"));
    std::fs::write(&sane, png(8192, 8192)).unwrap();
    std::fs::write(&huge, png(100_000, 100_000)).unwrap();
    assert_eq!(terramesh_data::image_io::image_size(&sane).unwrap(), (8192, 8192));
    assert!(matches!(terramesh_data::image_io::image_size(&huge), Err(DataError::BadImageSize { width: 100_000, .. })));
}
