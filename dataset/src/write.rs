//! The LeRobotDataset v3 files: frames in `data/chunk-CCC/file-FFF.parquet` (whole
//! episodes per file, a new file past the size limit, a new chunk every 1000 files),
//! `meta/episodes/chunk-000/file-000.parquet`, `meta/tasks.parquet` and `meta/info.json`.

use std::collections::HashMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::builder::{BinaryBuilder, StringBuilder};
use arrow_array::{
    ArrayRef, BooleanArray, FixedSizeListArray, Float32Array, Float64Array, Int64Array, ListArray, RecordBatch, StringArray, StructArray,
};
use arrow_buffer::OffsetBuffer;
use arrow_schema::{DataType, Field, Fields, Schema, SchemaRef};
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;

use crate::DatasetError;
use crate::source::Camera;

/// Files per chunk directory (LeRobot's `chunks_size`).
pub const CHUNKS_SIZE: usize = 1000;
/// `data_path` of `info.json`.
pub const DATA_PATH: &str = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";
/// Where the episodes metadata goes (one file: it is small).
pub const EPISODES_FILE: &str = "meta/episodes/chunk-000/file-000.parquet";
/// Rows per Parquet row group (bounds the writer's memory with images).
const ROW_GROUP_ROWS: usize = 1024;

/// A fixed-size list column's `Field` (HF datasets' `Sequence(length=n)`, item name `item`).
fn list_of(name: &str, item: DataType, n: usize) -> Field {
    Field::new(name, DataType::FixedSizeList(Arc::new(Field::new("item", item, true)), n as i32), false)
}

/// HF datasets' `Image` storage: `struct<bytes: binary, path: string>`.
fn image_fields() -> Fields {
    Fields::from(vec![Field::new("bytes", DataType::Binary, true), Field::new("path", DataType::Utf8, true)])
}

/// The frame columns, in order.
pub fn frame_schema(cameras: &[Camera]) -> SchemaRef {
    let mut fields = vec![
        list_of("observation.state", DataType::Float32, 16),
        list_of("action", DataType::Float32, 13),
        list_of("observation.tactile", DataType::Float32, 204),
    ];
    for c in cameras {
        fields.push(Field::new(format!("observation.images.{}", c.name), DataType::Struct(image_fields()), false));
    }
    fields.extend([
        Field::new("timestamp", DataType::Float32, false),
        Field::new("frame_index", DataType::Int64, false),
        Field::new("episode_index", DataType::Int64, false),
        Field::new("index", DataType::Int64, false),
        Field::new("task_index", DataType::Int64, false),
        Field::new("y_risk", DataType::Float32, false),
        Field::new("y_value", DataType::Float32, false),
        Field::new("rho", DataType::Float32, false),
        list_of("b_tac", DataType::Float32, 138),
        Field::new("m", DataType::Float32, false),
        Field::new("window_inside", DataType::Int64, false),
    ]);
    Arc::new(Schema::new(fields))
}

/// The columns of one episode's frames, row-major where a column is a vector.
#[derive(Debug, Default)]
pub struct Columns {
    /// 16 per frame.
    pub state: Vec<f32>,
    /// 13 per frame.
    pub action: Vec<f32>,
    /// 204 per frame.
    pub tactile: Vec<f32>,
    /// Per camera (in schema order), one encoded image per frame.
    pub images: Vec<Vec<Vec<u8>>>,
    /// Seconds since the episode's first frame.
    pub timestamp: Vec<f32>,
    /// `y_risk`.
    pub y_risk: Vec<f32>,
    /// `y_value`.
    pub y_value: Vec<f32>,
    /// `rho`.
    pub rho: Vec<f32>,
    /// 138 per frame.
    pub b_tac: Vec<f32>,
    /// `m`.
    pub m: Vec<f32>,
    /// Samples of the window inside the episode.
    pub window_inside: Vec<i64>,
}

fn fixed(values: Vec<f32>, n: usize) -> Result<ArrayRef, DatasetError> {
    let item = Arc::new(Field::new("item", DataType::Float32, true));
    Ok(Arc::new(FixedSizeListArray::try_new(item, n as i32, Arc::new(Float32Array::from(values)), None)?))
}

/// Where an episode's frames went.
#[derive(Debug, Clone, Copy)]
pub struct Placed {
    /// `data/chunk_index`.
    pub chunk: usize,
    /// `data/file_index`.
    pub file: usize,
    /// Global index of its first frame.
    pub from: i64,
    /// One past its last.
    pub to: i64,
}

fn open_data_file(path: &Path, schema: SchemaRef) -> Result<(ArrowWriter<File>, PathBuf), DatasetError> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|source| DatasetError::Write { path: dir.to_owned(), source })?;
    }
    let f = File::create(path).map_err(|source| DatasetError::Write { path: path.to_owned(), source })?;
    let props = WriterProperties::builder().set_compression(Compression::SNAPPY).set_max_row_group_row_count(Some(ROW_GROUP_ROWS)).build();
    Ok((ArrowWriter::try_new(f, schema, Some(props))?, path.to_owned()))
}

/// Writes the data files under `root`.
pub struct DataWriter {
    root: PathBuf,
    schema: SchemaRef,
    limit_bytes: u64,
    current: Option<(ArrowWriter<File>, PathBuf)>,
    files_done: usize,
    next_index: i64,
    /// Every data file written, relative to the root.
    pub files: Vec<String>,
}

impl DataWriter {
    /// A writer of `schema` rows into `root/data`, a new file once one passes `limit_bytes`.
    pub fn new(root: &Path, schema: SchemaRef, limit_bytes: u64) -> Self {
        Self { root: root.to_owned(), schema, limit_bytes, current: None, files_done: 0, next_index: 0, files: Vec::new() }
    }

    fn position(&self) -> (usize, usize) {
        (self.files_done / CHUNKS_SIZE, self.files_done % CHUNKS_SIZE)
    }

    /// Appends one episode (whole: an episode never spans two files).
    pub fn episode(&mut self, episode_index: i64, task_index: i64, c: Columns) -> Result<Placed, DatasetError> {
        let n = c.timestamp.len();
        let (chunk, file) = self.position();
        let from = self.next_index;
        let mut columns: Vec<ArrayRef> = vec![fixed(c.state, 16)?, fixed(c.action, 13)?, fixed(c.tactile, 204)?];
        for images in c.images {
            let mut bytes = BinaryBuilder::with_capacity(n, images.iter().map(Vec::len).sum());
            let mut paths = StringBuilder::new();
            for img in &images {
                bytes.append_value(img);
                paths.append_null();
            }
            let parts: Vec<ArrayRef> = vec![Arc::new(bytes.finish()), Arc::new(paths.finish())];
            columns.push(Arc::new(StructArray::try_new(image_fields(), parts, None)?));
        }
        columns.extend([
            Arc::new(Float32Array::from(c.timestamp)) as ArrayRef,
            Arc::new(Int64Array::from_iter_values(0..n as i64)),
            Arc::new(Int64Array::from(vec![episode_index; n])),
            Arc::new(Int64Array::from_iter_values(from..from + n as i64)),
            Arc::new(Int64Array::from(vec![task_index; n])),
            Arc::new(Float32Array::from(c.y_risk)),
            Arc::new(Float32Array::from(c.y_value)),
            Arc::new(Float32Array::from(c.rho)),
            fixed(c.b_tac, 138)?,
            Arc::new(Float32Array::from(c.m)),
            Arc::new(Int64Array::from(c.window_inside)),
        ]);
        let batch = RecordBatch::try_new(self.schema.clone(), columns)?;
        let writer = match self.current.as_mut() {
            Some((writer, _)) => writer,
            None => {
                let rel = format!("data/chunk-{chunk:03}/file-{file:03}.parquet");
                let opened = open_data_file(&self.root.join(&rel), self.schema.clone())?;
                self.files.push(rel);
                &mut self.current.insert(opened).0
            }
        };
        writer.write(&batch)?;
        // Whole episodes per file: the limit is checked between episodes, so a file
        // ends at the first episode boundary past it.
        let full = writer.bytes_written() as u64 + writer.in_progress_size() as u64 >= self.limit_bytes;
        self.next_index += n as i64;
        if full {
            self.close_file()?;
        }
        Ok(Placed { chunk, file, from, to: self.next_index })
    }

    fn close_file(&mut self) -> Result<(), DatasetError> {
        if let Some((writer, _)) = self.current.take() {
            writer.close()?;
            self.files_done += 1;
        }
        Ok(())
    }

    /// Finishes the last file.
    pub fn finish(mut self) -> Result<Vec<String>, DatasetError> {
        self.close_file()?;
        Ok(self.files)
    }
}

/// One row of `meta/episodes`.
#[derive(Debug, Clone, serde::Serialize)]
pub struct EpisodeRow {
    /// `episode_index`.
    pub episode_index: i64,
    /// The task (one per episode).
    pub task: String,
    /// Frames.
    pub length: i64,
    /// Where its frames are.
    #[serde(skip)]
    pub placed: Placed,
    /// Source file name.
    pub source: String,
    /// `success`, `failure` or `unlabelled`.
    pub outcome: String,
    /// `--task` of the run.
    pub task_name: String,
    /// Model hash or `teleop`.
    pub policy: String,
    /// Model id or `teleop`.
    pub model_id: String,
    /// Rate it was recorded at.
    pub record_hz: f64,
    /// Frames in the recording.
    pub frames_recorded: i64,
    /// Whether its frames were resampled to 30 Hz.
    pub resampled: bool,
    /// `Q_0.90(u)` of the episode.
    pub tactile_quantile: f64,
}

fn write_table(path: &Path, batch: RecordBatch) -> Result<(), DatasetError> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|source| DatasetError::Write { path: dir.to_owned(), source })?;
    }
    let f = File::create(path).map_err(|source| DatasetError::Write { path: path.to_owned(), source })?;
    let props = WriterProperties::builder().set_compression(Compression::SNAPPY).build();
    let mut w = ArrowWriter::try_new(f, batch.schema(), Some(props))?;
    w.write(&batch)?;
    w.close()?;
    Ok(())
}

/// `meta/episodes/chunk-000/file-000.parquet`: LeRobot v3's columns (`episode_index`,
/// `tasks`, `length`, `data/chunk_index`, `data/file_index`, `dataset_from_index`,
/// `dataset_to_index`, `meta/episodes/chunk_index`, `meta/episodes/file_index`) and ours
/// under `tacsushi/`.
pub fn write_episodes(root: &Path, rows: &[EpisodeRow]) -> Result<(), DatasetError> {
    let i64s = |f: &dyn Fn(&EpisodeRow) -> i64| Arc::new(Int64Array::from_iter_values(rows.iter().map(f))) as ArrayRef;
    let strs = |f: &dyn Fn(&EpisodeRow) -> &str| Arc::new(StringArray::from_iter_values(rows.iter().map(f))) as ArrayRef;
    let tasks = ListArray::try_new(
        Arc::new(Field::new("item", DataType::Utf8, true)),
        OffsetBuffer::from_lengths(rows.iter().map(|_| 1)),
        Arc::new(StringArray::from_iter_values(rows.iter().map(|r| r.task.as_str()))),
        None,
    )?;
    let columns: Vec<(&str, ArrayRef)> = vec![
        ("episode_index", i64s(&|r| r.episode_index)),
        ("tasks", Arc::new(tasks)),
        ("length", i64s(&|r| r.length)),
        ("data/chunk_index", i64s(&|r| r.placed.chunk as i64)),
        ("data/file_index", i64s(&|r| r.placed.file as i64)),
        ("dataset_from_index", i64s(&|r| r.placed.from)),
        ("dataset_to_index", i64s(&|r| r.placed.to)),
        ("meta/episodes/chunk_index", i64s(&|_| 0)),
        ("meta/episodes/file_index", i64s(&|_| 0)),
        ("tacsushi/source", strs(&|r| &r.source)),
        ("tacsushi/outcome", strs(&|r| &r.outcome)),
        ("tacsushi/task_name", strs(&|r| &r.task_name)),
        ("tacsushi/policy", strs(&|r| &r.policy)),
        ("tacsushi/model_id", strs(&|r| &r.model_id)),
        ("tacsushi/record_hz", Arc::new(Float64Array::from_iter_values(rows.iter().map(|r| r.record_hz)))),
        ("tacsushi/frames_recorded", i64s(&|r| r.frames_recorded)),
        ("tacsushi/resampled", Arc::new(BooleanArray::from(rows.iter().map(|r| r.resampled).collect::<Vec<_>>()))),
        ("tacsushi/tactile_quantile", Arc::new(Float64Array::from_iter_values(rows.iter().map(|r| r.tactile_quantile)))),
    ];
    let batch = RecordBatch::try_from_iter(columns)?;
    write_table(&root.join(EPISODES_FILE), batch)
}

/// `meta/tasks.parquet`: columns `task_index` and `task`, with pandas metadata making
/// `task` the index, as LeRobot's `pd.read_parquet` expects (`tasks.loc[task].task_index`).
pub fn write_tasks(root: &Path, tasks: &[String]) -> Result<(), DatasetError> {
    let pandas = serde_json::json!({
        "index_columns": ["task"],
        "column_indexes": [{"name": null, "field_name": null, "pandas_type": "unicode", "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": null},
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": null}
        ],
        "creator": {"library": "tacsushi-dataset", "version": env!("CARGO_PKG_VERSION")},
        "pandas_version": "2.2.0"
    });
    let schema = Schema::new(vec![Field::new("task_index", DataType::Int64, false), Field::new("task", DataType::Utf8, false)])
        .with_metadata(HashMap::from([("pandas".to_owned(), pandas.to_string())]));
    let batch = RecordBatch::try_new(
        Arc::new(schema),
        vec![
            Arc::new(Int64Array::from_iter_values(0..tasks.len() as i64)),
            Arc::new(StringArray::from_iter_values(tasks.iter().map(String::as_str))),
        ],
    )?;
    write_table(&root.join("meta/tasks.parquet"), batch)
}

#[cfg(test)]
mod tests {
    use super::*;
    use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;

    fn columns(n: usize) -> Columns {
        Columns {
            state: vec![0.5; 16 * n],
            action: vec![0.25; 13 * n],
            tactile: vec![1.0; 204 * n],
            images: Vec::new(),
            timestamp: (0..n).map(|j| j as f32 / 30.0).collect(),
            y_risk: vec![0.5; n],
            y_value: vec![0.5; n],
            rho: vec![1.0; n],
            b_tac: vec![0.0; 138 * n],
            m: vec![1.0; n],
            window_inside: vec![33; n],
        }
    }

    /// Past the size limit the next episode starts a new file; indices run on across files,
    /// and an episode is never split.
    #[test]
    fn episodes_roll_over_to_a_new_file_past_the_limit() {
        let tmp = tempfile::tempdir().unwrap();
        let mut w = DataWriter::new(tmp.path(), frame_schema(&[]), 1);
        let a = w.episode(0, 0, columns(5)).unwrap();
        let b = w.episode(1, 0, columns(7)).unwrap();
        assert_eq!((a.chunk, a.file, a.from, a.to), (0, 0, 0, 5));
        assert_eq!((b.chunk, b.file, b.from, b.to), (0, 1, 5, 12));
        assert_eq!(w.finish().unwrap(), ["data/chunk-000/file-000.parquet", "data/chunk-000/file-001.parquet"]);
        let rows = |f: &str| {
            let file = File::open(tmp.path().join(f)).unwrap();
            ParquetRecordBatchReaderBuilder::try_new(file).unwrap().build().unwrap().map(|b| b.unwrap().num_rows()).sum::<usize>()
        };
        assert_eq!((rows("data/chunk-000/file-000.parquet"), rows("data/chunk-000/file-001.parquet")), (5, 7));

        // Under the limit, both share one file.
        let tmp = tempfile::tempdir().unwrap();
        let mut w = DataWriter::new(tmp.path(), frame_schema(&[]), 100 << 20);
        let (a, b) = (w.episode(0, 0, columns(5)).unwrap(), w.episode(1, 0, columns(7)).unwrap());
        assert_eq!((a.file, b.file, b.from), (0, 0, 5));
        assert_eq!(w.finish().unwrap().len(), 1);
    }
}
