//! `meta/stats.json`: per-feature normalisation statistics in LeRobot's layout (what
//! `lerobot.datasets.utils.load_stats` reads and `compute_stats.aggregate_stats` merges).
//!
//! For every feature of `info.json` (the numeric columns, LeRobot's own `timestamp`,
//! `frame_index`, `episode_index`, `index`, `task_index` included, and every camera):
//!
//! ```json
//! "action": {"min": [..13], "max": [..13], "mean": [..13], "std": [..13], "count": [N],
//!            "q01": [..13], "q10": [..13], "q50": [..13], "q90": [..13], "q99": [..13]}
//! "observation.images.top": {"min": [[[r]], [[g]], [[b]]], ..., "count": [S]}
//! ```
//!
//! Computed the way LeRobot 0.4 computes them while recording, one episode at a time and
//! then merged (so memory is one episode's columns at most):
//!
//! - **per episode**, per dimension: min, max, mean, population std, and the quantiles
//!   q01 q10 q50 q90 q99 by linear interpolation between order statistics (numpy's default,
//!   Hyndman-Fan type 7; LeRobot 0.4.4 estimates them from a 5000-bin histogram instead),
//!   `count` = the episode's frames. Scalar features have shape `[1]`.
//! - **images**: LeRobot's deterministic sample of frames (`sample_indices`: all frames of an
//!   episode under 100, else `max(100, min(int(T^0.75), 10000))` frames at
//!   `round(linspace(0, T-1, k))`, half to even), decoded to RGB, downsampled as
//!   LeRobot's `auto_downsample_height_width` does (every `int(W/150)`-th pixel, `H` if taller,
//!   when `max(W, H) >= 300`), statistics per channel over every pixel of the sample, divided
//!   by 255 (values in [0, 1]), shape `(3, 1, 1)`; `count` = the sampled frames.
//! - **merged across episodes** as `aggregate_stats` does: min of mins, max of maxes, the
//!   count-weighted mean, the pooled (parallel) variance, and each quantile as the
//!   count-weighted mean of the episodes' quantiles; `count` = the sum.
//! - **non-finite values** (the NaN `y_value` of unlabelled episodes) are left out: a frame
//!   whose value of a feature is not finite does not count for that feature (its `count` says
//!   how many did); a feature with no finite frame at all is left out of the file. LeRobot's
//!   own computation would make every statistic of such a feature NaN.
//!
//! Arithmetic in f64 from the stored (f32 / i64) values; images from exact integer sums.

use std::collections::BTreeMap;
use std::path::Path;

use serde_json::{Value, json};

use crate::DatasetError;
use crate::source::Camera;
use crate::targets::quantile_sorted;
use crate::write::Columns;

/// Where the file goes (LeRobot's `STATS_PATH`).
pub const STATS_PATH: &str = "meta/stats.json";

/// LeRobot's `DEFAULT_QUANTILES` and their keys.
pub const QUANTILES: [(&str, f64); 5] = [("q01", 0.01), ("q10", 0.10), ("q50", 0.50), ("q90", 0.90), ("q99", 0.99)];

/// One episode's statistics of one feature (LeRobot's `compute_episode_stats` entry).
#[derive(Debug, Clone, PartialEq)]
pub struct Summary {
    /// Frames (or, for images, sampled frames) counted.
    pub count: u64,
    /// Per dimension.
    pub min: Vec<f64>,
    /// Per dimension.
    pub max: Vec<f64>,
    /// Per dimension.
    pub mean: Vec<f64>,
    /// Population variance per dimension.
    pub var: Vec<f64>,
    /// Per [`QUANTILES`] entry, per dimension.
    pub q: [Vec<f64>; 5],
}

/// Statistics of `rows` rows of `width` values, `value(row, dim)`; rows with a non-finite
/// value are left out. `None` when no row is left.
pub fn summarize(rows: usize, width: usize, value: impl Fn(usize, usize) -> f64) -> Option<Summary> {
    let keep: Vec<usize> = (0..rows).filter(|&r| (0..width).all(|d| value(r, d).is_finite())).collect();
    if keep.is_empty() {
        return None;
    }
    let n = keep.len();
    let mut s = Summary {
        count: n as u64,
        min: Vec::with_capacity(width),
        max: Vec::with_capacity(width),
        mean: Vec::with_capacity(width),
        var: Vec::with_capacity(width),
        q: Default::default(),
    };
    let mut col = Vec::with_capacity(n);
    for d in 0..width {
        col.clear();
        col.extend(keep.iter().map(|&r| value(r, d)));
        col.sort_by(f64::total_cmp);
        let mean = col.iter().sum::<f64>() / n as f64;
        let var = col.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / n as f64;
        s.min.push(col[0]);
        s.max.push(col[n - 1]);
        s.mean.push(mean);
        s.var.push(var);
        for (k, &(_, q)) in QUANTILES.iter().enumerate() {
            s.q[k].push(quantile_sorted(n as u64, q, |i| col[i as usize]));
        }
    }
    Some(s)
}

/// LeRobot's `sample_indices(T)`: which frames of a `T`-frame episode its image statistics use.
pub fn sample_indices(frames: usize) -> Vec<usize> {
    if frames == 0 {
        return Vec::new();
    }
    // estimate_num_samples(T, min 100, max 10_000, power 0.75)
    let k = frames.min(100).max(((frames as f64).powf(0.75) as usize).min(10_000));
    if k == 1 {
        return vec![0];
    }
    // np.round(np.linspace(0, T - 1, k)): i * step, the last exactly T - 1, half to even.
    let step = (frames - 1) as f64 / (k - 1) as f64;
    (0..k).map(|i| if i == k - 1 { frames - 1 } else { (i as f64 * step).round_ties_even() as usize }).collect()
}

/// LeRobot's `auto_downsample_height_width`: the pixel stride for a `width` x `height` image.
pub fn downsample_factor(width: u32, height: u32) -> u32 {
    if width.max(height) < 300 {
        return 1;
    }
    (if width > height { width / 150 } else { height / 150 }).max(1)
}

/// Per-channel pixel counts of an episode's sampled frames of one camera.
#[derive(Debug, Clone)]
struct Pixels {
    hist: [[u64; 256]; 3],
    frames: u64,
}

impl Pixels {
    fn new() -> Self {
        Self { hist: [[0; 256]; 3], frames: 0 }
    }

    fn add_jpeg(&mut self, jpeg: &[u8]) -> Result<(), String> {
        let img = crate::decode::decode_rgb8(jpeg).map_err(|e| e.to_string())?;
        let f = downsample_factor(img.width(), img.height());
        for y in (0..img.height()).step_by(f as usize) {
            for x in (0..img.width()).step_by(f as usize) {
                let p = img.get_pixel(x, y).0;
                for (hist, &v) in self.hist.iter_mut().zip(&p) {
                    hist[v as usize] += 1;
                }
            }
        }
        self.frames += 1;
        Ok(())
    }

    /// Statistics over the counted pixels, divided by 255; `count` = frames. Exact: integer
    /// sums, quantiles from the counts.
    fn summary(&self) -> Option<Summary> {
        if self.frames == 0 {
            return None;
        }
        let mut s = Summary { count: self.frames, min: vec![], max: vec![], mean: vec![], var: vec![], q: Default::default() };
        for h in &self.hist {
            let n: u64 = h.iter().sum();
            if n == 0 {
                return None;
            }
            let sum: u128 = h.iter().enumerate().map(|(v, &c)| v as u128 * c as u128).sum();
            let sq: u128 = h.iter().enumerate().map(|(v, &c)| (v * v) as u128 * c as u128).sum();
            let n128 = n as u128;
            // n * sum(x^2) - sum(x)^2 >= 0, exactly.
            let var = (n128 * sq - sum * sum) as f64 / (n128 * n128) as f64;
            let cum: Vec<u64> = h
                .iter()
                .scan(0u64, |acc, &c| {
                    *acc += c;
                    Some(*acc)
                })
                .collect();
            // The k-th smallest value (0-based): the first level whose cumulative count exceeds k.
            let at = |k: u64| cum.partition_point(|&c| c <= k) as f64;
            s.min.push(at(0) / 255.0);
            s.max.push(at(n - 1) / 255.0);
            s.mean.push(sum as f64 / n as f64 / 255.0);
            s.var.push(var / (255.0 * 255.0));
            for (k, &(_, q)) in QUANTILES.iter().enumerate() {
                s.q[k].push(quantile_sorted(n, q, at) / 255.0);
            }
        }
        Some(s)
    }
}

/// Episodes' statistics of one feature merged as LeRobot's `aggregate_feature_stats` does.
#[derive(Debug, Clone)]
struct Merged {
    count: u64,
    min: Vec<f64>,
    max: Vec<f64>,
    mean: Vec<f64>,
    /// Sum of squared deviations from `mean` (count * pooled variance).
    m2: Vec<f64>,
    /// Count-weighted sums of the quantiles.
    qsum: [Vec<f64>; 5],
}

impl Merged {
    fn new(s: &Summary) -> Self {
        let c = s.count as f64;
        Self {
            count: s.count,
            min: s.min.clone(),
            max: s.max.clone(),
            mean: s.mean.clone(),
            m2: s.var.iter().map(|v| v * c).collect(),
            qsum: s.q.clone().map(|q| q.iter().map(|v| v * c).collect()),
        }
    }

    /// Chan et al.'s pairwise update: the same pooled mean and variance as LeRobot's
    /// `sum((var_i + (mean_i - mean)^2) * count_i) / count`, without the cancellation.
    fn add(&mut self, s: &Summary) {
        let (na, nb) = (self.count as f64, s.count as f64);
        let n = na + nb;
        for d in 0..self.mean.len() {
            self.min[d] = self.min[d].min(s.min[d]);
            self.max[d] = self.max[d].max(s.max[d]);
            let delta = s.mean[d] - self.mean[d];
            self.mean[d] += delta * nb / n;
            self.m2[d] += s.var[d] * nb + delta * delta * na * nb / n;
        }
        for (acc, q) in self.qsum.iter_mut().zip(&s.q) {
            for (a, v) in acc.iter_mut().zip(q) {
                *a += v * nb;
            }
        }
        self.count += s.count;
    }

    fn json(&self, image: bool) -> Value {
        let n = self.count as f64;
        // Images as (3, 1, 1): [[[r]], [[g]], [[b]]].
        let shape = |v: Vec<f64>| -> Value { if image { json!(v.into_iter().map(|x| [[x]]).collect::<Vec<_>>()) } else { json!(v) } };
        let mut out = serde_json::Map::new();
        out.insert("min".into(), shape(self.min.clone()));
        out.insert("max".into(), shape(self.max.clone()));
        out.insert("mean".into(), shape(self.mean.clone()));
        out.insert("std".into(), shape(self.m2.iter().map(|m| (m / n).max(0.0).sqrt()).collect()));
        out.insert("count".into(), json!([self.count]));
        for (&(key, _), qsum) in QUANTILES.iter().zip(&self.qsum) {
            out.insert(key.into(), shape(qsum.iter().map(|v| v / n).collect()));
        }
        Value::Object(out)
    }
}

/// A feature's merged statistics so far (`None` until an episode had a finite frame).
#[derive(Debug)]
struct Feature {
    name: String,
    image: bool,
    merged: Option<Merged>,
}

impl Feature {
    fn add(&mut self, s: Option<Summary>) {
        match (s, self.merged.as_mut()) {
            (Some(s), Some(m)) => m.add(&s),
            (Some(s), None) => self.merged = Some(Merged::new(&s)),
            (None, _) => {}
        }
    }
}

/// Accumulates `meta/stats.json` one episode at a time.
#[derive(Debug)]
pub struct Stats {
    cameras: Vec<String>,
    features: Vec<Feature>,
}

/// The numeric frame columns, in schema order, as (name, width).
const NUMERIC: [(&str, usize); 14] = [
    ("observation.state", 16),
    ("action", 13),
    ("observation.tactile", 204),
    ("timestamp", 1),
    ("frame_index", 1),
    ("episode_index", 1),
    ("index", 1),
    ("task_index", 1),
    ("y_risk", 1),
    ("y_value", 1),
    ("rho", 1),
    ("b_tac", 138),
    ("m", 1),
    ("window_inside", 1),
];

impl Stats {
    /// Statistics of every feature of a dataset with these cameras.
    pub fn new(cameras: &[Camera]) -> Self {
        let numeric = NUMERIC.iter().map(|&(name, _)| Feature { name: name.to_owned(), image: false, merged: None });
        let images = cameras.iter().map(|c| Feature { name: format!("observation.images.{}", c.name), image: true, merged: None });
        Self { cameras: cameras.iter().map(|c| c.name.clone()).collect(), features: numeric.chain(images).collect() }
    }

    /// Adds one episode's frames, as written to `data/` (`first_index` = its first frame's
    /// `index`). An error names the frame and camera whose JPEG does not decode.
    pub fn episode(&mut self, c: &Columns, episode_index: i64, task_index: i64, first_index: i64) -> Result<(), String> {
        let n = c.timestamp.len();
        let vector = |v: &[f32], w: usize| summarize(n, w, |r, d| f64::from(v[r * w + d]));
        let scalar = |f: &dyn Fn(usize) -> f64| summarize(n, 1, |r, _| f(r));
        let summaries = [
            vector(&c.state, 16),
            vector(&c.action, 13),
            vector(&c.tactile, 204),
            vector(&c.timestamp, 1),
            scalar(&|r| r as f64),
            scalar(&|_| episode_index as f64),
            scalar(&|r| (first_index + r as i64) as f64),
            scalar(&|_| task_index as f64),
            vector(&c.y_risk, 1),
            vector(&c.y_value, 1),
            vector(&c.rho, 1),
            vector(&c.b_tac, 138),
            vector(&c.m, 1),
            scalar(&|r| c.window_inside[r] as f64),
        ];
        for (f, s) in self.features.iter_mut().zip(summaries) {
            f.add(s);
        }
        let picked = sample_indices(n);
        for (k, camera) in self.cameras.iter().enumerate() {
            let frames = c.images.get(k).map(Vec::as_slice).unwrap_or_default();
            let mut px = Pixels::new();
            for &i in &picked {
                let jpeg = frames.get(i).ok_or_else(|| format!("camera {camera}: {} image(s) for {n} frames", frames.len()))?;
                px.add_jpeg(jpeg).map_err(|e| format!("frame {i} of the output: camera {camera}: the JPEG does not decode ({e})"))?;
            }
            self.features[NUMERIC.len() + k].add(px.summary());
        }
        Ok(())
    }

    /// The file's contents: feature -> statistic -> values.
    pub fn to_json(&self) -> Value {
        let map: BTreeMap<&str, Value> =
            self.features.iter().filter_map(|f| f.merged.as_ref().map(|m| (f.name.as_str(), m.json(f.image)))).collect();
        json!(map)
    }

    /// Writes `root/meta/stats.json`.
    pub fn write(&self, root: &Path) -> Result<(), DatasetError> {
        let path = root.join(STATS_PATH);
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).map_err(|source| DatasetError::Write { path: dir.to_owned(), source })?;
        }
        let text = serde_json::to_string_pretty(&self.to_json()).unwrap_or_default() + "\n";
        std::fs::write(&path, text).map_err(|source| DatasetError::Write { path, source })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() <= 1e-12 * (1.0 + a.abs().max(b.abs()))
    }

    /// numpy: np.quantile([3, 1, 4, 1, 5], [.01, .1, .5, .9, .99]) = [1, 1, 3, 4.6, 4.96].
    #[test]
    fn episode_statistics_by_hand() {
        let v = [3.0f32, 1.0, 4.0, 1.0, 5.0];
        let s = summarize(5, 1, |r, _| f64::from(v[r])).unwrap();
        assert_eq!((s.count, s.min[0], s.max[0]), (5, 1.0, 5.0));
        assert!(close(s.mean[0], 2.8) && close(s.var[0], 2.56), "{s:?}");
        for (got, want) in s.q.iter().zip([1.0, 1.0, 3.0, 4.6, 4.96]) {
            assert!(close(got[0], want), "{got:?} vs {want}");
        }
    }

    /// A row with NaN is left out of its feature; a feature of only NaN gives nothing.
    #[test]
    fn non_finite_rows_are_left_out() {
        let v = [1.0, f64::NAN, 3.0];
        let s = summarize(3, 1, |r, _| v[r]).unwrap();
        assert_eq!((s.count, s.min[0], s.max[0], s.mean[0]), (2, 1.0, 3.0, 2.0));
        assert!(summarize(2, 1, |_, _| f64::NAN).is_none());
    }

    /// Merging episodes gives the statistics of all their frames (mean, variance, min,
    /// max exactly; quantiles as LeRobot's count-weighted mean).
    #[test]
    fn merged_episodes_pool_mean_and_variance() {
        let a = [1.0, 2.0, 3.0, 4.0];
        let b = [10.0, 20.0];
        let sa = summarize(4, 1, |r, _| a[r]).unwrap();
        let sb = summarize(2, 1, |r, _| b[r]).unwrap();
        let mut m = Merged::new(&sa);
        m.add(&sb);
        let j = m.json(false);
        // All six: mean 40/6, population variance (1+4+9+16+100+400)/6 - (40/6)^2.
        let mean: f64 = 40.0 / 6.0;
        let std = (530.0 / 6.0 - mean * mean).sqrt();
        assert!(close(j["mean"][0].as_f64().unwrap(), mean) && close(j["std"][0].as_f64().unwrap(), std), "{j}");
        assert_eq!((j["min"][0].as_f64(), j["max"][0].as_f64(), j["count"][0].as_u64()), (Some(1.0), Some(20.0), Some(6)));
        // q50: (2.5 * 4 + 15 * 2) / 6.
        assert!(close(j["q50"][0].as_f64().unwrap(), (2.5 * 4.0 + 15.0 * 2.0) / 6.0), "{j}");
    }

    /// LeRobot's sample: every frame under 100, then 100 evenly spread up to T^0.75 > 100.
    #[test]
    fn image_sample_matches_lerobot() {
        assert_eq!(sample_indices(0), Vec::<usize>::new());
        assert_eq!(sample_indices(1), vec![0]);
        assert_eq!(sample_indices(40), (0..40).collect::<Vec<_>>());
        let s = sample_indices(300);
        assert_eq!((s.len(), s[0], s[1], s[2], s[99]), (100, 0, 3, 6, 299));
        // np.round(np.linspace(0, 129, 100)).astype(int)[:6] = [0, 1, 3, 4, 5, 7]
        assert_eq!(sample_indices(130)[..6], [0, 1, 3, 4, 5, 7]);
        // int(20000 ** 0.75) = 1681
        assert_eq!(sample_indices(20000).len(), 1681);
        assert_eq!((downsample_factor(128, 96), downsample_factor(320, 240), downsample_factor(480, 640)), (1, 2, 4));
    }

    /// Image statistics from the pixel counts: exact, in [0, 1], (3, 1, 1).
    #[test]
    fn image_statistics_are_per_channel_over_pixels() {
        let mut px = Pixels::new();
        px.frames = 2;
        px.hist[0][0] = 2;
        px.hist[0][255] = 2;
        px.hist[1][51] = 4;
        px.hist[2][10] = 1;
        px.hist[2][20] = 3;
        let s = px.summary().unwrap();
        assert_eq!((s.count, s.min.clone(), s.max.clone()), (2, vec![0.0, 0.2, 10.0 / 255.0], vec![1.0, 0.2, 20.0 / 255.0]));
        assert!(close(s.mean[0], 0.5) && close(s.var[0], 0.25) && close(s.var[1], 0.0));
        // channel 2: [10, 20, 20, 20]: q10 = 10 + 0.3 * 10
        assert!(close(s.q[1][2], 13.0 / 255.0), "{:?}", s.q[1]);
        let mut m = Merged::new(&s);
        m.add(&s);
        let j = m.json(true);
        assert_eq!(j["mean"][1], json!([[0.2]]));
        assert_eq!(j["count"], json!([4]));
    }
}
