//! Rollout ratings in: CSV or JSONL, one row per rollout, checked row by row.
//!
//! CSV columns (a header row; column order is free, each column exactly once, no others):
//! `rollout_id, method, task, split, human_1..human_5, vlm_1..vlm_3`. A repeated, unknown
//! or unnamed column is an error on line 1 naming it.
//! JSONL: one object per line with the keys `rollout_id, method, task, split`,
//! `human` (an array of 5 ratings) and `vlm` (an array of 3); other keys are ignored.
//!
//! A rating is an integer on the anchored 1-5 scale (`4` and `4.0` are both accepted).
//! `split` is `ID` or `OOD` (any case), and a task keeps one split throughout the file.
//! Every problem is reported with its line number and field, all of them at once.

use std::collections::HashMap;
use std::fmt;
use std::path::{Path, PathBuf};

/// Human raters per rollout in the paper's protocol.
pub const HUMAN_RATERS: usize = 5;
/// VLM raters per rollout in the paper's protocol.
pub const VLM_RATERS: usize = 3;

/// The input encodings.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    /// Comma-separated values with a header row.
    Csv,
    /// One JSON object per line.
    Jsonl,
}

impl Format {
    /// The format a file name implies: `.csv`, or `.jsonl` / `.ndjson`.
    pub fn from_path(path: &Path) -> Option<Format> {
        match path.extension()?.to_str()?.to_ascii_lowercase().as_str() {
            "csv" => Some(Format::Csv),
            "jsonl" | "ndjson" => Some(Format::Jsonl),
            _ => None,
        }
    }
}

/// Whether a task is one of the training tasks or a held-out variant.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize)]
pub enum Split {
    /// In-distribution.
    #[serde(rename = "ID")]
    Id,
    /// Out-of-distribution (held-out ingredient).
    #[serde(rename = "OOD")]
    Ood,
}

impl fmt::Display for Split {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        // `pad`, not `write_str`, so that table widths apply.
        f.pad(match self {
            Split::Id => "ID",
            Split::Ood => "OOD",
        })
    }
}

/// One rollout and its eight ratings, as read.
#[derive(Debug, Clone, PartialEq)]
pub struct Rollout {
    /// Unique within the file.
    pub id: String,
    /// Method (policy variant), e.g. `M6`.
    pub method: String,
    /// Task (food category), e.g. `rice ball`.
    pub task: String,
    /// ID or OOD.
    pub split: Split,
    /// The five human ratings, 1-5.
    pub human: [u8; HUMAN_RATERS],
    /// The three VLM ratings, 1-5.
    pub vlm: [u8; VLM_RATERS],
    /// 1-based line of the row in the input (for messages).
    pub line: usize,
}

/// One problem in the input: where it is and what is wrong.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct InputError {
    /// 1-based line number (the CSV header is line 1).
    pub line: usize,
    /// The column or key at fault, empty when the whole row is.
    pub field: String,
    /// What is wrong and what is expected.
    pub message: String,
}

impl fmt::Display for InputError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.field.is_empty() {
            write!(f, "line {}: {}", self.line, self.message)
        } else {
            write!(f, "line {}, field {}: {}", self.line, self.field, self.message)
        }
    }
}

/// Why a file could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum LoadError {
    /// The file could not be read.
    #[error("cannot read {path}: {source}")]
    Io {
        /// The input file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// The file was read but has errors; each names its line and field.
    #[error("{} input error(s) in {}", .errors.len(), .path.display())]
    Invalid {
        /// The input file.
        path: PathBuf,
        /// Every problem found, in line order.
        errors: Vec<InputError>,
    },
}

/// Reads and checks a ratings file.
pub fn load(path: &Path, format: Format) -> Result<Vec<Rollout>, LoadError> {
    let text = std::fs::read_to_string(path).map_err(|source| LoadError::Io { path: path.to_owned(), source })?;
    parse(&text, format).map_err(|errors| LoadError::Invalid { path: path.to_owned(), errors })
}

/// Parses and checks ratings text; on failure returns every problem found, in line order.
pub fn parse(text: &str, format: Format) -> Result<Vec<Rollout>, Vec<InputError>> {
    let mut errors = Vec::new();
    let raw = match format {
        Format::Csv => raw_csv(text, &mut errors),
        Format::Jsonl => raw_jsonl(text, &mut errors),
    };
    let rollouts = check(raw, &mut errors);
    if rollouts.is_empty() && errors.is_empty() {
        errors.push(InputError { line: 1, field: String::new(), message: "no rollouts: the input has no data rows".into() });
    }
    errors.sort_by_key(|e| e.line);
    if errors.is_empty() { Ok(rollouts) } else { Err(errors) }
}

/// A rating cell before checking: text from CSV, a JSON value from JSONL.
enum RawRating {
    Text(String),
    Json(serde_json::Value),
}

/// A row with its fields located but not yet checked.
struct RawRow {
    line: usize,
    id: Option<String>,
    method: Option<String>,
    task: Option<String>,
    split: Option<String>,
    /// (field name, value) per human rating, in rater order.
    human: Vec<(String, RawRating)>,
    vlm: Vec<(String, RawRating)>,
}

fn err(errors: &mut Vec<InputError>, line: usize, field: &str, message: impl Into<String>) {
    errors.push(InputError { line, field: field.to_owned(), message: message.into() });
}

const TEXT_COLUMNS: [&str; 4] = ["rollout_id", "method", "task", "split"];

fn raw_csv(text: &str, errors: &mut Vec<InputError>) -> Vec<RawRow> {
    let mut reader = csv::ReaderBuilder::new().has_headers(false).flexible(true).from_reader(text.as_bytes());
    let mut records = reader.records();
    let header = match records.next() {
        None => return Vec::new(),
        Some(Err(e)) => {
            err(errors, 1, "", format!("unreadable CSV header: {e}"));
            return Vec::new();
        }
        Some(Ok(h)) => h,
    };
    let names: Vec<String> = header.iter().map(|n| n.trim().to_owned()).collect();
    let column = |name: &str| names.iter().position(|n| n == name);
    let mut header_ok = true;
    // Each column once, and only the known ones: a repeated column would be read from its
    // first copy and an unknown one (a typo, an extra rater's score) silently ignored.
    let known = expected_header();
    let known: Vec<&str> = known.split(',').collect();
    let extra_rater = |name: &str| {
        [("human_", HUMAN_RATERS), ("vlm_", VLM_RATERS)]
            .iter()
            .any(|(prefix, count)| name.strip_prefix(prefix).and_then(|i| i.parse::<usize>().ok()).is_some_and(|i| i == 0 || i > *count))
    };
    for (i, name) in names.iter().enumerate() {
        if name.is_empty() {
            err(errors, 1, "", format!("column {} has no name (a stray comma?); the header is {known}", i + 1, known = known.join(",")));
            header_ok = false;
        } else if let Some(first) = names[..i].iter().position(|n| n == name) {
            err(errors, 1, name, format!("duplicate column {name}: columns {} and {}; each column appears once", first + 1, i + 1));
            header_ok = false;
        } else if !known.contains(&name.as_str()) && !extra_rater(name) {
            // (A rater past the protocol's count is reported below, as a wrong count.)
            err(errors, 1, name, format!("unknown column {name}; the header has exactly the columns {} (in any order)", known.join(",")));
            header_ok = false;
        }
    }
    for name in TEXT_COLUMNS {
        if column(name).is_none() {
            err(errors, 1, name, format!("missing column {name} (the header needs {})", expected_header()));
            header_ok = false;
        }
    }
    let mut rater_columns = |prefix: &str, count: usize| -> Vec<(String, usize)> {
        let mut found = Vec::new();
        for i in 1..=count {
            let name = format!("{prefix}_{i}");
            match column(&name) {
                Some(c) => found.push((name, c)),
                None => {
                    err(
                        errors,
                        1,
                        &name,
                        format!(
                            "wrong count of raters: missing column {name}; each rollout has {count} ratings {prefix}_1..{prefix}_{count}"
                        ),
                    );
                    header_ok = false;
                }
            }
        }
        // A column past the protocol's count means the file has more raters than it.
        for name in &names {
            if let Some(i) = name.strip_prefix(&format!("{prefix}_")).and_then(|i| i.parse::<usize>().ok())
                && (i == 0 || i > count)
            {
                err(
                    errors,
                    1,
                    name,
                    format!("wrong count of raters: column {name}; the protocol has exactly {count}, {prefix}_1..{prefix}_{count}"),
                );
                header_ok = false;
            }
        }
        found
    };
    let human_cols = rater_columns("human", HUMAN_RATERS);
    let vlm_cols = rater_columns("vlm", VLM_RATERS);
    if !header_ok {
        return Vec::new();
    }
    let index = |name: &str| column(name).unwrap_or(usize::MAX);
    let (id_c, method_c, task_c, split_c) = (index("rollout_id"), index("method"), index("task"), index("split"));
    let mut rows = Vec::new();
    for record in records {
        let record = match record {
            Ok(r) => r,
            Err(e) => {
                let line = e.position().map_or(0, |p| p.line() as usize);
                err(errors, line, "", format!("unreadable CSV row: {e}"));
                continue;
            }
        };
        let line = record.position().map_or(0, |p| p.line() as usize);
        if record.len() == 1 && record.get(0).is_some_and(|c| c.trim().is_empty()) {
            continue;
        }
        if record.len() != names.len() {
            err(errors, line, "", format!("{} fields, the header has {}", record.len(), names.len()));
            continue;
        }
        let cell = |c: usize| record.get(c).map(|v| v.trim().to_owned());
        let raters = |cols: &[(String, usize)]| -> Vec<(String, RawRating)> {
            cols.iter().map(|(name, c)| (name.clone(), RawRating::Text(cell(*c).unwrap_or_default()))).collect()
        };
        rows.push(RawRow {
            line,
            id: cell(id_c),
            method: cell(method_c),
            task: cell(task_c),
            split: cell(split_c),
            human: raters(&human_cols),
            vlm: raters(&vlm_cols),
        });
    }
    rows
}

/// The first top-level key that `line` (a JSON object) repeats, if one.
fn repeated_key(line: &str) -> Option<String> {
    struct Keys;
    impl<'de> serde::de::Visitor<'de> for Keys {
        type Value = Option<String>;
        fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
            f.write_str("a JSON object")
        }
        fn visit_map<A: serde::de::MapAccess<'de>>(self, mut map: A) -> Result<Self::Value, A::Error> {
            let mut seen = std::collections::HashSet::new();
            let mut repeated = None;
            while let Some(key) = map.next_key::<String>()? {
                map.next_value::<serde::de::IgnoredAny>()?;
                if !seen.insert(key.clone()) && repeated.is_none() {
                    repeated = Some(key);
                }
            }
            Ok(repeated)
        }
    }
    let mut de = serde_json::Deserializer::from_str(line);
    serde::Deserializer::deserialize_map(&mut de, Keys).ok().flatten()
}

fn raw_jsonl(text: &str, errors: &mut Vec<InputError>) -> Vec<RawRow> {
    let mut rows = Vec::new();
    for (i, text_line) in text.lines().enumerate() {
        let line = i + 1;
        if text_line.trim().is_empty() {
            continue;
        }
        let object = match serde_json::from_str::<serde_json::Value>(text_line) {
            Ok(serde_json::Value::Object(o)) => {
                // serde_json keeps the last of a repeated key: a row that says two
                // things is refused, as a CSV header that repeats a column is.
                if let Some(key) = repeated_key(text_line) {
                    err(errors, line, &key, format!("key {key} appears more than once; each key appears once"));
                    continue;
                }
                o
            }
            Ok(_) => {
                err(errors, line, "", "not a JSON object");
                continue;
            }
            Err(e) => {
                err(errors, line, "", format!("not valid JSON: {e}"));
                continue;
            }
        };
        let mut text_field = |key: &str| -> Option<String> {
            match object.get(key) {
                None | Some(serde_json::Value::Null) => None,
                Some(serde_json::Value::String(s)) => Some(s.trim().to_owned()),
                // Integer ids are common in exports; keep them as text.
                Some(serde_json::Value::Number(n)) if key == "rollout_id" && n.is_u64() => Some(n.to_string()),
                Some(other) => {
                    err(errors, line, key, format!("expected a string, found {other}"));
                    Some(String::new())
                }
            }
        };
        let (id, method, task, split) = (text_field("rollout_id"), text_field("method"), text_field("task"), text_field("split"));
        let mut raters = |key: &str, count: usize| -> Vec<(String, RawRating)> {
            match object.get(key) {
                Some(serde_json::Value::Array(values)) => {
                    if values.len() != count {
                        err(
                            errors,
                            line,
                            key,
                            format!("wrong count of raters: {} ratings, the protocol has exactly {count}", values.len()),
                        );
                    }
                    values.iter().enumerate().map(|(i, v)| (format!("{key}[{i}]"), RawRating::Json(v.clone()))).collect()
                }
                None => {
                    err(errors, line, key, format!("missing: an array of {count} ratings"));
                    Vec::new()
                }
                Some(other) => {
                    err(errors, line, key, format!("expected an array of {count} ratings, found {other}"));
                    Vec::new()
                }
            }
        };
        let human = raters("human", HUMAN_RATERS);
        let vlm = raters("vlm", VLM_RATERS);
        rows.push(RawRow { line, id, method, task, split, human, vlm });
    }
    rows
}

/// One rating: an integer 1-5 (`4.0` counts as 4).
fn rating(raw: &RawRating) -> Result<u8, String> {
    let value = match raw {
        RawRating::Text(t) if t.is_empty() => return Err("missing rating".into()),
        RawRating::Text(t) => t.parse::<f64>().map_err(|_| format!("{t:?} is not a number; ratings are integers 1-5"))?,
        RawRating::Json(serde_json::Value::Number(n)) => n.as_f64().ok_or_else(|| format!("{n} is not a rating 1-5"))?,
        RawRating::Json(serde_json::Value::Null) => return Err("missing rating".into()),
        RawRating::Json(other) => return Err(format!("expected a number, found {other}")),
    };
    if !(1.0..=5.0).contains(&value) {
        return Err(format!("rating {value} is outside the anchored 1-5 scale"));
    }
    if value.fract() != 0.0 {
        return Err(format!("rating {value} is not an integer; the anchored scale is 1, 2, 3, 4, 5"));
    }
    Ok(value as u8)
}

fn ratings<const N: usize>(line: usize, raw: &[(String, RawRating)], errors: &mut Vec<InputError>) -> Option<[u8; N]> {
    let mut out = [0u8; N];
    let mut ok = raw.len() == N; // a wrong count is reported where it was found
    for (i, (field, value)) in raw.iter().enumerate() {
        match rating(value) {
            Ok(r) if i < N => out[i] = r,
            Ok(_) => {}
            Err(message) => {
                err(errors, line, field, message);
                ok = false;
            }
        }
    }
    ok.then_some(out)
}

fn required(line: usize, field: &str, value: Option<String>, errors: &mut Vec<InputError>) -> Option<String> {
    match value {
        Some(v) if !v.is_empty() => Some(v),
        _ => {
            err(errors, line, field, "missing value");
            None
        }
    }
}

fn check(raw: Vec<RawRow>, errors: &mut Vec<InputError>) -> Vec<Rollout> {
    let mut rollouts = Vec::new();
    let mut first_line_of_id: HashMap<String, usize> = HashMap::new();
    let mut split_of_task: HashMap<String, (Split, usize)> = HashMap::new();
    for row in raw {
        let line = row.line;
        let id = required(line, "rollout_id", row.id, errors);
        if let Some(id) = &id {
            if let Some(first) = first_line_of_id.get(id) {
                err(errors, line, "rollout_id", format!("duplicate rollout id {id:?} (first on line {first})"));
            } else {
                first_line_of_id.insert(id.clone(), line);
            }
        }
        let method = required(line, "method", row.method, errors);
        let task = required(line, "task", row.task, errors);
        let split = required(line, "split", row.split, errors).and_then(|s| match s.to_ascii_uppercase().as_str() {
            "ID" => Some(Split::Id),
            "OOD" => Some(Split::Ood),
            _ => {
                err(errors, line, "split", format!("{s:?} is neither ID nor OOD"));
                None
            }
        });
        if let (Some(task), Some(split)) = (&task, split) {
            match split_of_task.get(task) {
                Some((other, first)) if *other != split => {
                    err(errors, line, "split", format!("task {task:?} is {split} here but {other} on line {first}; a task has one split"))
                }
                Some(_) => {}
                None => {
                    split_of_task.insert(task.clone(), (split, line));
                }
            }
        }
        let human = ratings::<HUMAN_RATERS>(line, &row.human, errors);
        let vlm = ratings::<VLM_RATERS>(line, &row.vlm, errors);
        if let (Some(id), Some(method), Some(task), Some(split), Some(human), Some(vlm)) = (id, method, task, split, human, vlm) {
            rollouts.push(Rollout { id, method, task, split, human, vlm, line });
        }
    }
    rollouts
}

/// The CSV header this tool reads, for messages and `--help`.
pub fn expected_header() -> String {
    let mut names: Vec<String> = TEXT_COLUMNS.iter().map(|s| s.to_string()).collect();
    names.extend((1..=HUMAN_RATERS).map(|i| format!("human_{i}")));
    names.extend((1..=VLM_RATERS).map(|i| format!("vlm_{i}")));
    names.join(",")
}

/// Writes rollouts as JSONL in this tool's input format (used to convert CSV).
pub fn to_jsonl(rollouts: &[Rollout]) -> String {
    let mut out = String::new();
    for r in rollouts {
        let row = serde_json::json!({
            "rollout_id": r.id, "method": r.method, "task": r.task, "split": r.split,
            "human": r.human, "vlm": r.vlm,
        });
        out.push_str(&row.to_string());
        out.push('\n');
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    const HEADER: &str = "rollout_id,method,task,split,human_1,human_2,human_3,human_4,human_5,vlm_1,vlm_2,vlm_3\n";

    fn csv_errors(body: &str) -> Vec<InputError> {
        parse(&format!("{HEADER}{body}"), Format::Csv).expect_err("the input should be refused")
    }

    fn one(errors: &[InputError]) -> (usize, &str, &str) {
        assert_eq!(errors.len(), 1, "{errors:?}");
        (errors[0].line, errors[0].field.as_str(), errors[0].message.as_str())
    }

    #[test]
    fn reads_a_good_csv_with_columns_in_any_order() {
        let text = " vlm_3,vlm_2,vlm_1,human_5,human_4,human_3,human_2,human_1,split,task,method,rollout_id\n\
                    1,2,3,1,2,3,4,5,ood,salmon,M6,r1\n";
        let r = parse(text, Format::Csv).unwrap();
        assert_eq!(r.len(), 1);
        assert_eq!(r[0].human, [5, 4, 3, 2, 1]);
        assert_eq!(r[0].vlm, [3, 2, 1]);
        assert_eq!((r[0].split, r[0].line, r[0].task.as_str()), (Split::Ood, 2, "salmon"));
    }

    #[test]
    fn a_rating_outside_1_to_5_names_its_line_and_field() {
        let e = csv_errors("a,M1,seaweed,ID,3,3,3,3,3,3,3,3\nb,M1,seaweed,ID,3,3,6,3,3,3,3,3\n");
        let (line, field, message) = one(&e);
        assert_eq!((line, field), (3, "human_3"));
        assert!(message.contains("outside the anchored 1-5 scale"), "{message}");
        let e = csv_errors("a,M1,seaweed,ID,3,3,3,3,3,3,0,3\n");
        assert_eq!((one(&e).0, one(&e).1), (2, "vlm_2"));
        let e = csv_errors("a,M1,seaweed,ID,3,3,3,3,3,3,2.5,3\n");
        assert!(one(&e).2.contains("not an integer"));
        let e = csv_errors("a,M1,seaweed,ID,3,3,3,3,three,3,2,3\n");
        assert_eq!(one(&e).1, "human_5");
    }

    #[test]
    fn integral_decimals_are_ratings() {
        let r = parse(&format!("{HEADER}a,M1,seaweed,ID,3.0,3,3,3,3,3,3,5.0\n"), Format::Csv).unwrap();
        assert_eq!(r[0].vlm[2], 5);
    }

    #[test]
    fn wrong_count_of_raters_in_csv_header_and_rows() {
        let four = "rollout_id,method,task,split,human_1,human_2,human_3,human_4,vlm_1,vlm_2,vlm_3\na,M1,t,ID,3,3,3,3,3,3,3\n";
        let e = parse(four, Format::Csv).unwrap_err();
        let (line, field, message) = one(&e);
        assert_eq!((line, field), (1, "human_5"));
        assert!(message.contains("wrong count of raters"), "{message}");
        let four_vlm = HEADER.replace("vlm_3\n", "vlm_3,vlm_4\n");
        let e = parse(&format!("{four_vlm}a,M1,t,ID,3,3,3,3,3,3,3,3,3\n"), Format::Csv).unwrap_err();
        assert_eq!((one(&e).0, one(&e).1), (1, "vlm_4"));
        // An empty rating cell: a rater is missing on that row.
        let e = csv_errors("a,M1,t,ID,3,3,3,3,,3,3,3\n");
        assert_eq!((one(&e).0, one(&e).1, one(&e).2), (2, "human_5", "missing rating"));
        // A short row.
        let e = csv_errors("a,M1,t,ID,3,3,3,3,3,3,3\n");
        assert_eq!(one(&e).0, 2);
        assert!(one(&e).2.contains("11 fields, the header has 12"));
    }

    #[test]
    fn a_repeated_or_unknown_column_is_refused_naming_it_on_the_header_line() {
        // Every column, and a rating column again: which of the two is the rating?
        let e = parse(&HEADER.replace('\n', ",human_3\na,M1,t,ID,3,3,3,3,3,3,3,3,5\n"), Format::Csv).unwrap_err();
        let (line, field, message) = one(&e);
        assert_eq!((line, field), (1, "human_3"));
        assert!(message.contains("duplicate column human_3") && message.contains("columns 7 and 13"), "{message}");
        // In place of another: both the repeat and the missing column are reported.
        let twice = HEADER.replace("human_3,human_4", "human_3,human_3");
        let e = parse(&format!("{twice}a,M1,t,ID,3,3,3,3,3,3,3,3\n"), Format::Csv).unwrap_err();
        let got: Vec<(usize, &str)> = e.iter().map(|e| (e.line, e.field.as_str())).collect();
        assert_eq!(got.len(), 2, "{e:?}");
        assert!(got.contains(&(1, "human_3")) && got.contains(&(1, "human_4")), "{e:?}");
        // A repeated text column, all else present.
        let e = parse(&HEADER.replace("\n", ",task\na,M1,t,ID,3,3,3,3,3,3,3,3,u\n"), Format::Csv).unwrap_err();
        let (line, field, message) = one(&e);
        assert_eq!((line, field), (1, "task"));
        assert!(message.contains("duplicate column task"), "{message}");
        // An unknown column (a typo of a rater, a note): refused, not ignored.
        let e = parse(&HEADER.replace("\n", ",note\na,M1,t,ID,3,3,3,3,3,3,3,3,x\n"), Format::Csv).unwrap_err();
        let (line, field, message) = one(&e);
        assert_eq!((line, field), (1, "note"));
        assert!(message.contains("unknown column note") && message.contains("rollout_id,method"), "{message}");
        let e = parse(&HEADER.replace("\n", ",\na,M1,t,ID,3,3,3,3,3,3,3,3,\n"), Format::Csv).unwrap_err();
        assert_eq!((one(&e).0, one(&e).1), (1, ""));
        assert!(one(&e).2.contains("column 13 has no name"), "{}", one(&e).2);
    }

    #[test]
    fn duplicate_rollout_ids_name_both_lines() {
        let e = csv_errors("a,M1,t,ID,3,3,3,3,3,3,3,3\nb,M1,t,ID,3,3,3,3,3,3,3,3\na,M2,t,ID,3,3,3,3,3,3,3,3\n");
        let (line, field, message) = one(&e);
        assert_eq!((line, field), (4, "rollout_id"));
        assert!(message.contains("\"a\"") && message.contains("first on line 2"), "{message}");
    }

    #[test]
    fn split_must_be_id_or_ood_and_constant_per_task() {
        let e = csv_errors("a,M1,t,ID,3,3,3,3,3,3,3,3\nb,M2,t,OOD,3,3,3,3,3,3,3,3\nc,M2,u,held-out,3,3,3,3,3,3,3,3\n");
        assert_eq!(e.len(), 2, "{e:?}");
        assert_eq!((e[0].line, e[0].field.as_str()), (3, "split"));
        assert!(e[0].message.contains("line 2"));
        assert_eq!((e[1].line, e[1].field.as_str()), (4, "split"));
    }

    #[test]
    fn every_error_is_reported_not_just_the_first() {
        let e = csv_errors(",M1,t,ID,9,3,3,3,3,3,3,3\nb,,t,ID,3,3,3,3,3,3,3,0\n");
        let got: Vec<(usize, &str)> = e.iter().map(|e| (e.line, e.field.as_str())).collect();
        assert_eq!(got, [(2, "rollout_id"), (2, "human_1"), (3, "method"), (3, "vlm_3")]);
    }

    #[test]
    fn empty_input_is_an_error() {
        assert_eq!(parse(HEADER, Format::Csv).unwrap_err()[0].line, 1);
        assert!(parse("", Format::Jsonl).is_err());
    }

    #[test]
    fn jsonl_reads_and_checks_counts_ranges_and_duplicates() {
        let good = r#"{"rollout_id":"a","method":"M1","task":"salmon","split":"OOD","human":[1,2,3,4,5],"vlm":[5,4,3]}"#;
        let r = parse(&format!("{good}\n\n"), Format::Jsonl).unwrap();
        assert_eq!((r[0].human, r[0].vlm, r[0].line), ([1, 2, 3, 4, 5], [5, 4, 3], 1));
        let text = format!(
            "{good}\n{}\n{}\n{}\nnot json\n",
            r#"{"rollout_id":"b","method":"M1","task":"salmon","split":"OOD","human":[1,2,3,4],"vlm":[5,4,3]}"#,
            r#"{"rollout_id":"c","method":"M1","task":"salmon","split":"OOD","human":[1,2,3,4,5],"vlm":[5,4,7]}"#,
            r#"{"rollout_id":"a","method":"M1","task":"salmon","split":"OOD","human":[1,2,3,4,5],"vlm":[5,4,3]}"#,
        );
        let e = parse(&text, Format::Jsonl).unwrap_err();
        let got: Vec<(usize, &str)> = e.iter().map(|e| (e.line, e.field.as_str())).collect();
        assert_eq!(got, [(2, "human"), (3, "vlm[2]"), (4, "rollout_id"), (5, "")]);
        assert!(e[0].message.contains("wrong count of raters: 4 ratings"), "{}", e[0].message);
    }

    #[test]
    fn format_from_extension() {
        assert_eq!(Format::from_path(Path::new("a/b.CSV")), Some(Format::Csv));
        assert_eq!(Format::from_path(Path::new("b.jsonl")), Some(Format::Jsonl));
        assert_eq!(Format::from_path(Path::new("b.ndjson")), Some(Format::Jsonl));
        assert_eq!(Format::from_path(Path::new("b.txt")), None);
        assert_eq!(Format::from_path(Path::new("b")), None);
    }

    #[test]
    fn jsonl_refuses_a_repeated_key() {
        let line = r#"{"rollout_id":"r1","rollout_id":"r2","method":"M1","task":"t","split":"ID","human":[4,3,3,3,3],"vlm":[3,3,2]}"#;
        let e = parse(line, Format::Jsonl).unwrap_err();
        assert_eq!(e[0].to_string(), "line 1, field rollout_id: key rollout_id appears more than once; each key appears once");
    }

    #[test]
    fn jsonl_round_trip() {
        let r = parse(&format!("{HEADER}a,M1,rice ball,ID,1,2,3,4,5,3,2,1\n"), Format::Csv).unwrap();
        let back = parse(&to_jsonl(&r), Format::Jsonl).unwrap();
        assert_eq!((back[0].human, back[0].vlm, &back[0].task), (r[0].human, r[0].vlm, &r[0].task));
    }
}
