//! PEM checks both ends run on their TLS files before handing them to rustls,
//! so that a wrong file is refused with what is wrong in it, not with a
//! handshake failure later.

use rustls_pki_types::pem::{self, PemObject};
use rustls_pki_types::{CertificateDer, PrivateKeyDer};

/// Why `pem_bytes` holds no usable certificate chain, if it does not: every
/// `CERTIFICATE` block must decode and there must be at least one.
pub fn certificates_problem(pem_bytes: &[u8]) -> Option<String> {
    let mut count = 0;
    for cert in CertificateDer::pem_slice_iter(pem_bytes) {
        if let Err(e) = cert {
            return Some(reason(e, "CERTIFICATE"));
        }
        count += 1;
    }
    (count == 0).then(|| reason(pem::Error::NoItemsFound, "CERTIFICATE"))
}

/// Why `pem_bytes` holds no usable private key, if it does not.
pub fn private_key_problem(pem_bytes: &[u8]) -> Option<String> {
    PrivateKeyDer::from_pem_slice(pem_bytes).err().map(|e| reason(e, "PRIVATE KEY"))
}

/// A PEM parse error as one line, naming the block that was `wanted`.
fn reason(error: pem::Error, wanted: &str) -> String {
    match error {
        pem::Error::NoItemsFound => format!("no PEM `{wanted}` block found (expected `-----BEGIN {wanted}-----`)"),
        pem::Error::MissingSectionEnd { end_marker } => {
            format!("invalid PEM: missing `{}`", String::from_utf8_lossy(&end_marker).trim())
        }
        pem::Error::IllegalSectionStart { line } => {
            format!("invalid PEM: malformed line `{}`", String::from_utf8_lossy(&line).trim())
        }
        pem::Error::Base64Decode(e) => format!("invalid PEM: bad base64 ({e})"),
        other => format!("invalid PEM: {other}"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn problems_name_the_block_and_what_is_wrong() {
        assert!(certificates_problem(b"").is_some_and(|r| r.contains("-----BEGIN CERTIFICATE-----")));
        assert!(private_key_problem(b"hello").is_some_and(|r| r.contains("PRIVATE KEY")));
        let cut = b"-----BEGIN CERTIFICATE-----\nMIIB\n";
        assert_eq!(certificates_problem(cut).as_deref(), Some("invalid PEM: missing `CERTIFICATE`"));
    }
}
