//! Reading an OpenLKA clip: the per-clip 10 Hz CSV and the 2 Hz `frame_NNNN.jpg` frames.
//!
//! The CSV names `Time` twice (seconds since route start, first column; seconds since the CSV
//! start, third from last). Like pandas, the second is read as `Time.1`. Files have 69 columns
//! or 68 (no `unix_time`); columns are looked up by name, never by position.
//!
//! **Frame-to-row rule.** The sample does not record when frame 0 was taken relative to the
//! CSV. This reader anchors frame 0 at the CSV's first row and maps frame k (taken 0.5·k s after
//! frame 0) to the row whose `Time.1` is nearest to `anchor_s + 0.5·k` (ties: the earlier row).
//! `anchor_s` defaults to 0. The rule is deterministic and keeps consecutive frames 5 rows
//! apart, as their 2 Hz / 10 Hz rates require; it does not claim the true alignment.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};

use super::CanSnapshot;

/// Seconds between two consecutive frames of a clip (frames are extracted at 2 Hz).
pub const FRAME_PERIOD_S: f64 = 0.5;

/// The CSV rows of one clip.
#[derive(Debug)]
pub struct ClipCsv {
    path: PathBuf,
    columns: HashMap<String, usize>,
    rows: Vec<csv::StringRecord>,
    /// `Time.1` of each row, seconds since the CSV start.
    times: Vec<f64>,
}

impl ClipCsv {
    pub fn open(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref().to_path_buf();
        let mut reader = csv::ReaderBuilder::new()
            .has_headers(true)
            .from_path(&path)
            .with_context(|| format!("opening clip CSV {}", path.display()))?;
        let header = reader
            .headers()
            .with_context(|| format!("reading the header of {}", path.display()))?
            .clone();
        let columns = column_index(&header);
        let rows = reader
            .records()
            .enumerate()
            .map(|(i, r)| r.with_context(|| format!("{}: data row {i}", path.display())))
            .collect::<Result<Vec<_>>>()?;
        if rows.is_empty() {
            bail!("{}: no data rows", path.display());
        }
        let mut clip = ClipCsv {
            path,
            columns,
            rows,
            times: Vec::new(),
        };
        clip.times = (0..clip.rows.len())
            .map(|row| clip.number(row, "Time.1"))
            .collect::<Result<_>>()?;
        Ok(clip)
    }

    pub fn len(&self) -> usize {
        self.rows.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rows.is_empty()
    }

    /// The row for frame `frame_index` under the documented rule, anchored at `anchor_s`.
    pub fn row_for_frame(&self, frame_index: usize, anchor_s: f64) -> usize {
        let target = anchor_s + FRAME_PERIOD_S * frame_index as f64;
        let mut best = 0;
        for (row, t) in self.times.iter().enumerate() {
            if (t - target).abs() < (self.times[best] - target).abs() {
                best = row;
            }
        }
        best
    }

    /// The snapshot at `row`, validated.
    pub fn snapshot(&self, row: usize) -> Result<CanSnapshot> {
        let snap = CanSnapshot {
            vEgo: self.number(row, "vEgo")?,
            aEgo: self.number(row, "aEgo")?,
            op_lat_enable: self.boolean(row, "op_lat_enable")?,
            op_lane_left_prob: self.number(row, "op_lane_left_prob")?,
            op_lane_right_prob: self.number(row, "op_lane_right_prob")?,
            op_ll_left_prob: self.number(row, "op_ll_left_prob")?,
            op_ll_right_prob: self.number(row, "op_ll_right_prob")?,
            op_curvature_desired: self.number(row, "op_curvature_desired")?,
            steer_angle_torque_sensor: self.number(row, "steer_angle_torque_sensor")?,
            steer_torque: self.number(row, "steer_torque")?,
            op_curvature_actual: self.optional(row, "op_curvature_actual", Self::number)?,
            op_state_steer_angle: self.optional(row, "op_state_steer_angle", Self::number)?,
            op_state_steer_torque: self.optional(row, "op_state_steer_torque", Self::number)?,
            steer_torque_driver: self.optional(row, "steer_torque_driver", Self::number)?,
            steer_override: self.optional(row, "steer_override", Self::number)?,
            op_enable: self.optional(row, "op_enable", Self::boolean)?,
            op_left_laneline: self.optional(row, "op_left_laneline", Self::number)?,
            op_right_laneline: self.optional(row, "op_right_laneline", Self::number)?,
            LKA_error: self.optional(row, "LKA_error", Self::number)?,
            latOutput: self.optional(row, "latOutput", Self::number)?,
            op_lane_change_state: self.optional(row, "op_lane_change_state", |c, r, n| {
                Ok(c.cell(r, n)?.to_string())
            })?,
            has_lead: self.optional(row, "has_lead", Self::boolean)?,
        };
        snap.validate()
            .with_context(|| format!("{}: row {row}", self.path.display()))?;
        Ok(snap)
    }

    /// The snapshot for frame `frame_index` (anchor 0, see the module docs).
    pub fn snapshot_for_frame(&self, frame_index: usize) -> Result<CanSnapshot> {
        self.snapshot(self.row_for_frame(frame_index, 0.0))
    }

    fn cell(&self, row: usize, name: &str) -> Result<&str> {
        let col = *self
            .columns
            .get(name)
            .with_context(|| format!("{}: no column `{name}`", self.path.display()))?;
        let record = self
            .rows
            .get(row)
            .with_context(|| format!("{}: no row {row}", self.path.display()))?;
        record
            .get(col)
            .with_context(|| format!("{}: row {row} has no column `{name}`", self.path.display()))
    }

    fn number(&self, row: usize, name: &str) -> Result<f64> {
        let text = self.cell(row, name)?;
        text.trim().parse().with_context(|| {
            format!(
                "{}: row {row}, `{name}` = {text:?} is not a number",
                self.path.display()
            )
        })
    }

    fn boolean(&self, row: usize, name: &str) -> Result<bool> {
        match self.cell(row, name)?.trim() {
            "True" | "true" | "1" => Ok(true),
            "False" | "false" | "0" => Ok(false),
            other => bail!(
                "{}: row {row}, `{name}` = {other:?} is not a boolean",
                self.path.display()
            ),
        }
    }

    /// A column that may be absent or empty in a row; both read as `None`.
    fn optional<T>(
        &self,
        row: usize,
        name: &str,
        read: impl Fn(&Self, usize, &str) -> Result<T>,
    ) -> Result<Option<T>> {
        if !self.columns.contains_key(name) || self.cell(row, name)?.trim().is_empty() {
            return Ok(None);
        }
        read(self, row, name).map(Some)
    }
}

/// Column name → index; a repeated name gets `.1`, `.2`, … as pandas does.
fn column_index(header: &csv::StringRecord) -> HashMap<String, usize> {
    let mut columns = HashMap::new();
    for (i, name) in header.iter().enumerate() {
        let mut key = name.to_string();
        let mut n = 0;
        while columns.contains_key(&key) {
            n += 1;
            key = format!("{name}.{n}");
        }
        columns.insert(key, i);
    }
    columns
}

/// A clip folder (`<a--b>/`) and its CSV (`<a--b>.csv` beside it).
#[derive(Debug)]
pub struct Clip {
    pub dir: PathBuf,
    pub csv: ClipCsv,
}

impl Clip {
    /// Opens the clip whose frames are in `dir`; the CSV is `dir` with `.csv` appended.
    pub fn open(dir: impl AsRef<Path>) -> Result<Self> {
        let dir = dir.as_ref().to_path_buf();
        let csv_path = dir.with_extension("csv");
        let csv = ClipCsv::open(&csv_path)?;
        Ok(Clip { dir, csv })
    }

    pub fn frame_path(&self, frame_index: usize) -> PathBuf {
        self.dir.join(format!("frame_{frame_index:04}.jpg"))
    }

    /// Frame indices present in the folder, ascending.
    pub fn frame_indices(&self) -> Result<Vec<usize>> {
        let mut indices = Vec::new();
        for entry in std::fs::read_dir(&self.dir)
            .with_context(|| format!("listing clip folder {}", self.dir.display()))?
        {
            let name = entry?.file_name();
            let name = name.to_string_lossy();
            if let Some(k) = name
                .strip_prefix("frame_")
                .and_then(|s| s.strip_suffix(".jpg"))
                .and_then(|s| s.parse().ok())
            {
                indices.push(k);
            }
        }
        indices.sort_unstable();
        Ok(indices)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const SAMPLE: &str = "../shared/data/openlka-failure-sample";
    const CLIP_69: &str = "CHEVROLET_SILVERADO/dc7716b32bf25574/0000006c--f420f7aa12/1--2";
    const CSV_68: &str =
        "CHEVROLET_SILVERADO_1500_2020/dc7716b32bf25574/2024-02-03--00-17-20/1--5.csv";

    #[test]
    fn duplicate_time_column_is_read_as_time_dot_one() {
        let header = csv::StringRecord::from(vec!["Time", "vEgo", "Time", "Time"]);
        let cols = column_index(&header);
        assert_eq!(cols["Time"], 0);
        assert_eq!(cols["Time.1"], 2);
        assert_eq!(cols["Time.2"], 3);
    }

    #[test]
    fn reads_a_69_column_clip_and_maps_frames_five_rows_apart() {
        let clip = Clip::open(format!("{SAMPLE}/{CLIP_69}")).unwrap();
        assert_eq!(clip.csv.len(), 600);
        assert_eq!(clip.csv.row_for_frame(0, 0.0), 0);
        // Rows are 0.1 s apart on average but jitter; frame 2 (1.0 s) lands near row 10.
        let row2 = clip.csv.row_for_frame(2, 0.0);
        assert!((9..=11).contains(&row2), "{row2}");
        // Row 0 of this clip, read independently from the CSV text.
        let snap = clip.csv.snapshot(0).unwrap();
        assert_eq!(snap.vEgo, 17.076473236083984);
        assert_eq!(snap.op_lane_left_prob, 0.9222479462623596);
        assert_eq!(snap.op_state_steer_angle, Some(-50.5));
        assert!(!snap.op_lat_enable);
        assert_eq!(snap.op_lane_change_state.as_deref(), Some("off"));
        assert_eq!(clip.frame_indices().unwrap(), (0..=10).collect::<Vec<_>>());
        assert!(clip.frame_path(3).ends_with("frame_0003.jpg"));
    }

    #[test]
    fn reads_a_68_column_clip() {
        let csv = ClipCsv::open(format!("{SAMPLE}/{CSV_68}")).unwrap();
        assert!(!csv.columns.contains_key("unix_time"));
        for k in 0..11 {
            csv.snapshot_for_frame(k).unwrap();
        }
    }

    #[test]
    fn missing_file_names_the_path() {
        let err = ClipCsv::open("no/such/clip.csv").unwrap_err();
        assert!(format!("{err:#}").contains("no/such/clip.csv"));
    }
}
