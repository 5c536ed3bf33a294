//! The `openlka` style against the dataset itself: every binary and instance figure in the
//! OpenLKA sample is recovered to its 512x256 content (`guidance::teacher`, PIL's
//! `transform((512, 256), EXTENT, (80, 118.4, 576, 366.4), BILINEAR)`), drawn again by our
//! renderer and compared with the original file (mean absolute error inside and outside the
//! axes box). Both directions are checked at once: the renderer, and the recovery the
//! distillation's labels and the LaneNet scores are made with.

use std::path::{Path, PathBuf};

use image::RgbImage;
use lkalert::guidance::render::{
    binary_image, encode_jpeg_q75, instance_image, openlka_figure, render, Style,
};
use lkalert::guidance::teacher::{recover_binary, recover_image};
use lkalert::guidance::{Guidance, LaneSummary};

const DATA: &str = "../shared/data/openlka-failure-sample";

fn figures(dir: &Path, prefix: &str, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            figures(&path, prefix, out);
        } else if path
            .file_name()
            .unwrap()
            .to_string_lossy()
            .starts_with(prefix)
        {
            out.push(path);
        }
    }
}

/// Sums of absolute differences and pixel counts, inside and outside the box.
#[derive(Default)]
struct Error {
    inside: (f64, usize),
    outside: (f64, usize),
}

impl Error {
    fn add(&mut self, ours: &RgbImage, theirs: &RgbImage) {
        for (x, y, p) in ours.enumerate_pixels() {
            let q = theirs.get_pixel(x, y);
            let d: f64 = (0..3).map(|c| (p[c] as f64 - q[c] as f64).abs()).sum();
            let inside = (80..576).contains(&x) && (118..366).contains(&y);
            let slot = if inside {
                &mut self.inside
            } else {
                &mut self.outside
            };
            slot.0 += d;
            slot.1 += 3;
        }
    }
    fn mae(&self) -> (f64, f64) {
        (
            self.inside.0 / self.inside.1 as f64,
            self.outside.0 / self.outside.1 as f64,
        )
    }
}

fn check(prefix: &str, draw: impl Fn(&RgbImage) -> RgbImage) {
    let mut files = vec![];
    figures(Path::new(DATA), prefix, &mut files);
    assert!(
        files.len() >= 100,
        "expected the OpenLKA sample's {prefix} figures, found {}",
        files.len()
    );
    let (mut raw, mut jpeg) = (Error::default(), Error::default());
    let mut worst: (f64, String) = (0.0, String::new());
    for path in &files {
        let theirs = image::open(path).unwrap().to_rgb8();
        assert_eq!(theirs.dimensions(), (640, 480), "{}", path.display());
        let ours = openlka_figure(&draw(&theirs)).unwrap();
        let mut one = Error::default();
        one.add(&ours, &theirs);
        if one.mae().0 > worst.0 {
            worst = (one.mae().0, path.display().to_string());
        }
        raw.add(&ours, &theirs);
        let reencoded = image::load_from_memory(&encode_jpeg_q75(&ours).unwrap())
            .unwrap()
            .to_rgb8();
        jpeg.add(&reencoded, &theirs);
    }
    let ((ri, ro), (ji, jo)) = (raw.mae(), jpeg.mae());
    println!("{prefix}: {} figures; MAE inside/outside: raw {ri:.3}/{ro:.3}, JPEG q75 {ji:.3}/{jo:.3}; worst inside {:.3} ({})", files.len(), worst.0, worst.1);
    for (name, inside, outside) in [("raw", ri, ro), ("jpeg", ji, jo)] {
        assert!(
            inside <= 2.0,
            "{prefix} {name}: MAE inside the box {inside}"
        );
        assert!(
            outside <= 1.5,
            "{prefix} {name}: MAE outside the box {outside}"
        );
    }
}

#[test]
fn binary_figures_match_the_dataset() {
    check("binary_", |figure| {
        binary_image(&recover_binary(figure).unwrap()).unwrap()
    });
}

#[test]
fn instance_figures_match_the_dataset() {
    check("instance_", |figure| recover_image(figure).unwrap());
}

#[test]
fn instance_image_is_minmax_truncated_bgr() {
    // Channel c of pixel i = i * (c + 1); channel 3 is never shown. Expected values from the
    // public `minmax_scale` + `np.array(..., np.uint8)` + `[:, :, (2, 1, 0)]` in numpy (float32).
    let n = 512 * 256;
    let embedding: Vec<f32> = (0..n)
        .flat_map(|i| (0..4).map(move |c| (i * (c + 1)) as f32))
        .collect();
    let img = instance_image(&embedding, 4).unwrap();
    for (i, expected) in [
        (1000u32, [1, 1, 1]),
        (77777, [151, 151, 151]),
        (131071, [254, 254, 254]),
    ] {
        assert_eq!(img.get_pixel(i % 512, i / 512).0, expected, "pixel {i}");
    }
    let g = Guidance {
        binary: vec![0; n],
        embedding,
        embedding_dims: 4,
        summary: empty_summary(),
    };
    let (b, i) = render(&g, Style::Plain).unwrap();
    assert_eq!((b.dimensions(), i.dimensions()), ((512, 256), (512, 256)));
    let (b, i) = render(&g, Style::OpenLka).unwrap();
    assert_eq!((b.dimensions(), i.dimensions()), ((640, 480), (640, 480)));
    assert!(instance_image(&[0.0; 10], 4).is_err());
}

fn empty_summary() -> LaneSummary {
    LaneSummary {
        lane_count: 0,
        lane_pixels: 0,
        noise_pixels: 0,
        coverage_left: 0.0,
        coverage_right: 0.0,
        nearest_left_offset: None,
        nearest_right_offset: None,
        lanes: vec![],
        clustering_skipped: false,
    }
}
