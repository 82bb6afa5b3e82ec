//! Throw-away certificates from rcgen, and the client's TLS options for them,
//! for the tests that serve TLS (`security`, `connection_limits`). rcgen is a
//! dev-dependency, so this is not in the support library: those tests
//! include it with `#[path = "support/pki.rs"] mod pki;`.

use std::time::Duration;

use rcgen::{BasicConstraints, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa, Issuer, KeyPair, KeyUsagePurpose};
use tacsushi_client::{ClientIdentity, ConnectOptions, TlsOptions};

/// A self-signed CA named `name`: its certificate (PEM), and the issuer that signs with its key.
pub fn new_ca(name: &str) -> (String, Issuer<'static, KeyPair>) {
    let mut params = CertificateParams::new(Vec::<String>::new()).unwrap();
    params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    params.distinguished_name.push(DnType::CommonName, name);
    params.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign, KeyUsagePurpose::DigitalSignature];
    let key = KeyPair::generate().unwrap();
    let cert = params.self_signed(&key).unwrap();
    (cert.pem(), Issuer::new(params, key))
}

/// A certificate for `names` (the first one also its common name) for
/// `usage`, signed by `issuer`: (certificate, key), both PEM.
pub fn new_leaf(issuer: &Issuer<'static, KeyPair>, names: &[&str], usage: ExtendedKeyUsagePurpose) -> (String, String) {
    let mut params = CertificateParams::new(names.iter().map(|n| n.to_string()).collect::<Vec<_>>()).unwrap();
    params.distinguished_name.push(DnType::CommonName, names[0]);
    params.key_usages = vec![KeyUsagePurpose::DigitalSignature];
    params.extended_key_usages = vec![usage];
    params.use_authority_key_identifier_extension = true;
    let key = KeyPair::generate().unwrap();
    let cert = params.signed_by(&key, issuer).unwrap();
    (cert.pem(), key.serialize_pem())
}

/// Client options for TLS trusting the CA `ca` (PEM), with a client
/// certificate and key (PEM) for mutual TLS, and a name to check the server's
/// certificate against instead of the URL's host; a 5 s connect timeout.
pub fn tls(ca: &str, identity: Option<(&str, &str)>, server_name: Option<&str>) -> ConnectOptions {
    ConnectOptions {
        tls: Some(TlsOptions {
            ca_pem: ca.as_bytes().to_vec(),
            client_identity: identity
                .map(|(cert, key)| ClientIdentity { cert_pem: cert.as_bytes().to_vec(), key_pem: key.as_bytes().to_vec() }),
            server_name: server_name.map(str::to_owned),
        }),
        connect_timeout: Duration::from_secs(5),
        ..ConnectOptions::default()
    }
}
