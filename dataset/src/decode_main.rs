//! `tacsushi-image-decode`: camera frames decoded exactly as the policy server decodes
//! them, over a pipe, for training code (see `tacsushi_dataset::decode`).

use std::io::{BufReader, BufWriter};
use std::process::ExitCode;

const HELP: &str = "\
tacsushi-image-decode: decode JPEG/PNG camera frames exactly as tacsushi-server does

Reads frames on stdin (each: u32 little-endian length, then the encoded bytes) and
answers each on stdout (u32 width, u32 height, width x height x 3 bytes of RGB8; a frame
that does not decode answers 0, 0, a u32 length and the error). Training code runs it as
a subprocess so that it trains on the pixels the server will compute
(train/tacsushi_train/spec.py does). Exit 0 at the end of stdin, 1 on a broken stream.";

fn main() -> ExitCode {
    if std::env::args().skip(1).any(|a| a == "-h" || a == "--help") {
        println!("{HELP}");
        return ExitCode::SUCCESS;
    }
    if let Some(a) = std::env::args().nth(1) {
        eprintln!("tacsushi-image-decode: unexpected argument '{a}' (it takes none; see --help)");
        return ExitCode::from(2);
    }
    let stdin = std::io::stdin().lock();
    let stdout = std::io::stdout().lock();
    match tacsushi_dataset::decode::serve(BufReader::new(stdin), BufWriter::new(stdout)) {
        Ok(_) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("tacsushi-image-decode: {e}");
            ExitCode::FAILURE
        }
    }
}
