//! Reading recordings back: `inspect` (counts and metadata, truncation-tolerant) and `read_counts`.

use super::*;

/// Reads a recording, finished or left by a killed process, with the MCAP
/// streaming reader (memory bounded by the largest chunk, not the file) and
/// reports messages per topic and the metadata records.
///
/// A file without summary and footer is not an error: reading stops at the
/// truncation, `complete` is `false` and `truncation` says why. This is the
/// recovery path for a killed run; `mcap recover` (MCAP CLI) rewrites such a
/// file into a complete one. Chunk and data-section CRCs are checked.
pub fn inspect(path: &Path) -> Result<Inspection, RecordError> {
    let mut file = File::open(path).map_err(|source| RecordError::Open { path: path.to_owned(), source })?;
    let len = file.metadata()?.len();
    let limit = tacsushi_client::replay::record_length_limit(len);
    let mut reader = LinearReader::new_with_options(
        LinearReaderOptions::default()
            .with_validate_chunk_crcs(true)
            .with_validate_data_section_crc(true)
            .with_validate_summary_section_crc(true)
            .with_record_length_limit(limit),
    );
    let mut out = Inspection::default();
    let mut topics: HashMap<u16, String> = HashMap::new();
    let mut past_data_end = false;
    // Records read, and bytes read since the last one: a file that ends with
    // nothing after its last complete record was cut between records (a
    // killed recorder leaves that), not in the middle of one.
    let mut records = 0u64;
    let mut read_since_record = 0usize;
    loop {
        let record = match reader.next_event() {
            None => {
                out.complete = true;
                break;
            }
            Some(Err(err)) if records == 0 => {
                let reason = match err {
                    _ if len == 0 => "the file is empty".to_owned(),
                    mcap::McapError::BadMagic => "it does not start with the MCAP magic bytes".to_owned(),
                    other => other.to_string(),
                };
                return Err(RecordError::NotMcap { path: path.to_owned(), reason });
            }
            Some(Err(mcap::McapError::UnexpectedEof)) if read_since_record == 0 => {
                out.truncation = Some(
                    "the file ends after its last complete record, without the summary and footer of a finished recording \
                     (the recorder did not finish it: killed or crashed)"
                        .to_owned(),
                );
                break;
            }
            // A record longer than the whole file (the limit) was cut by the
            // end of the file: a torn tail, not a corrupt length. (Compressed
            // chunks are large compared with what follows them.)
            Some(Err(mcap::McapError::RecordTooLarge { opcode, len: record_len })) => {
                out.truncation = Some(format!(
                    "unexpected end of file in the middle of a record (opcode {opcode:02x}, {record_len} bytes, past the end of the file)"
                ));
                break;
            }
            Some(Err(err)) => {
                out.truncation = Some(err.to_string());
                break;
            }
            Some(Ok(LinearReadEvent::ReadRequest(need))) => {
                let read = read_retrying(&mut file, reader.insert(need))?;
                read_since_record += read;
                reader.notify_read(read);
                continue;
            }
            Some(Ok(LinearReadEvent::Record { data, opcode })) => match mcap::parse_record(opcode, data) {
                Ok(record) => {
                    records += 1;
                    read_since_record = 0;
                    record
                }
                Err(err) => {
                    out.truncation = Some(err.to_string());
                    break;
                }
            },
        };
        match record {
            Record::Channel(channel) => {
                out.messages.entry(channel.topic.clone()).or_insert(0);
                topics.insert(channel.id, channel.topic);
            }
            Record::Message { header, .. } if !past_data_end => {
                let Some(topic) = topics.get(&header.channel_id) else {
                    out.truncation = Some(format!("message on unknown channel {}", header.channel_id));
                    break;
                };
                *out.messages.entry(topic.clone()).or_insert(0) += 1;
                out.log_time_range = Some(match out.log_time_range {
                    None => (header.log_time, header.log_time),
                    Some((lo, hi)) => (lo.min(header.log_time), hi.max(header.log_time)),
                });
            }
            Record::Metadata(m) => {
                out.metadata.insert(m.name, m.metadata);
            }
            Record::DataEnd(_) => past_data_end = true,
            _ => {}
        }
    }
    Ok(out)
}

/// Reads a finished (or `mcap recover`ed) recording and counts messages per
/// topic. A file that ends early gives [`RecordError::Incomplete`], which
/// still carries the counts read; use [`inspect`] to read such files without
/// an error.
pub fn read_counts(path: &Path) -> Result<BTreeMap<String, u64>, RecordError> {
    let inspection = inspect(path)?;
    if inspection.complete {
        Ok(inspection.messages)
    } else {
        Err(RecordError::Incomplete {
            path: path.to_owned(),
            messages: inspection.messages,
            reason: inspection.truncation.unwrap_or_else(|| "ends early".to_owned()),
        })
    }
}
