//! Command-line flags for a secured connection, shared by `tacsushi-bench`
//! and `tacsushi-executor`: flatten [`ConnectArgs`] into a clap parser and
//! turn it into [`ConnectOptions`] with [`ConnectArgs::apply`].

use std::path::{Path, PathBuf};

use crate::connect::{ConnectOptions, TlsOptions};
use crate::error::{ClientError, Result};

/// TLS and bearer-token flags.
///
/// The flags are `global`, so they may follow a subcommand. Environment
/// variables: `TACSUSHI_TLS_CA`, `TACSUSHI_CLIENT_CERT`, `TACSUSHI_CLIENT_KEY`,
/// `TACSUSHI_TLS_SERVER_NAME`, `TACSUSHI_TOKEN_FILE` and `TACSUSHI_TOKEN`. The
/// client certificate variables differ from the server's `TACSUSHI_TLS_CERT`
/// and `TACSUSHI_TLS_KEY` so that a shell configured for a server does not
/// make its clients present the server's certificate; the token variables are
/// the same on both sides on purpose (one shared secret).
#[derive(Debug, Clone, Default, clap::Args)]
pub struct ConnectArgs {
    /// PEM CA certificate(s) that signed the server's certificate; needed for
    /// https:// servers (there is no system root store).
    #[arg(long, global = true, env = "TACSUSHI_TLS_CA", value_name = "PEM")]
    pub tls_ca: Option<PathBuf>,

    /// PEM client certificate for servers that require mutual TLS (with --tls-key).
    #[arg(long, global = true, env = "TACSUSHI_CLIENT_CERT", value_name = "PEM", requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,

    /// PEM private key of --tls-cert.
    #[arg(long, global = true, env = "TACSUSHI_CLIENT_KEY", value_name = "PEM", requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,

    /// Name to verify the server certificate against instead of the URL's host.
    #[arg(long, global = true, env = "TACSUSHI_TLS_SERVER_NAME", value_name = "NAME")]
    pub tls_server_name: Option<String>,

    /// File holding the bearer token sent as `authorization: Bearer <token>`
    /// (surrounding whitespace is ignored). Preferred over --token, which other
    /// users can see in the process list.
    #[arg(long, global = true, env = "TACSUSHI_TOKEN_FILE", value_name = "FILE")]
    pub token_file: Option<PathBuf>,

    /// Bearer token sent as `authorization: Bearer <token>` on every call.
    #[arg(long, global = true, env = "TACSUSHI_TOKEN", hide_env_values = true, value_name = "TOKEN")]
    pub token: Option<String>,
}

impl ConnectArgs {
    /// `opts` with the token and TLS settings of these flags. Errors
    /// ([`ClientError::InvalidOptions`]) name the flag and file at fault.
    pub fn apply(&self, mut opts: ConnectOptions) -> Result<ConnectOptions> {
        opts.token = match (&self.token, &self.token_file) {
            (Some(_), Some(_)) => {
                return Err(ClientError::InvalidOptions(
                    "both --token (TACSUSHI_TOKEN) and --token-file (TACSUSHI_TOKEN_FILE) are set; give the token one way only".to_owned(),
                ));
            }
            (Some(token), None) => Some(checked_token(token, "--token (TACSUSHI_TOKEN)")?),
            (None, Some(path)) => Some(read_token(path)?),
            (None, None) => opts.token,
        };
        let client = match (&self.tls_cert, &self.tls_key) {
            (Some(cert), Some(key)) => Some((cert.as_path(), key.as_path())),
            (None, None) => None,
            _ => {
                return Err(ClientError::InvalidOptions("--tls-cert and --tls-key go together; give both or neither".to_owned()));
            }
        };
        match &self.tls_ca {
            Some(ca) => opts.tls = Some(TlsOptions::from_files(ca, client, self.tls_server_name.clone())?),
            None if client.is_some() || self.tls_server_name.is_some() => {
                return Err(ClientError::InvalidOptions(
                    "--tls-cert, --tls-key and --tls-server-name need --tls-ca (the CA that signed the server's certificate)".to_owned(),
                ));
            }
            None => {}
        }
        Ok(opts)
    }

    /// [`ConnectArgs::apply`] on the default options.
    pub fn to_options(&self) -> Result<ConnectOptions> {
        self.apply(ConnectOptions::default())
    }
}

fn read_token(path: &Path) -> Result<String> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| ClientError::InvalidOptions(format!("cannot read --token-file {}: {e}", path.display())))?;
    checked_token(&text, &format!("--token-file {}", path.display()))
}

fn checked_token(token: &str, origin: &str) -> Result<String> {
    let token = token.trim();
    if token.is_empty() {
        return Err(ClientError::InvalidOptions(format!("the bearer token from {origin} is empty")));
    }
    Ok(token.to_owned())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn token_sources_are_exclusive_and_trimmed() {
        let dir = std::env::temp_dir().join(format!("tacsushi-connect-args-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("token");
        std::fs::write(&file, "  s3cret\n").unwrap();

        let args = ConnectArgs { token_file: Some(file.clone()), ..Default::default() };
        assert_eq!(args.to_options().unwrap().token.as_deref(), Some("s3cret"));

        let both = ConnectArgs { token_file: Some(file.clone()), token: Some("x".into()), ..Default::default() };
        assert!(both.to_options().unwrap_err().to_string().contains("one way only"));

        std::fs::write(&file, "\n").unwrap();
        let err = args.to_options().unwrap_err().to_string();
        assert!(err.contains("--token-file") && err.contains("empty"), "{err}");

        let missing = ConnectArgs { token_file: Some(dir.join("absent")), ..Default::default() };
        let err = missing.to_options().unwrap_err().to_string();
        assert!(err.contains("cannot read --token-file") && err.contains("absent"), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn tls_flags_name_the_file_at_fault() {
        let ca = ConnectArgs { tls_ca: Some("/nonexistent/ca.pem".into()), ..Default::default() };
        let err = ca.to_options().unwrap_err().to_string();
        assert!(err.contains("--tls-ca file /nonexistent/ca.pem"), "{err}");

        let no_ca = ConnectArgs { tls_server_name: Some("robot".into()), ..Default::default() };
        assert!(no_ca.to_options().unwrap_err().to_string().contains("need --tls-ca"));

        let dir = std::env::temp_dir().join(format!("tacsushi-connect-args-tls-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let bad = dir.join("ca.pem");
        std::fs::write(&bad, "hello").unwrap();
        let args = ConnectArgs { tls_ca: Some(bad.clone()), ..Default::default() };
        let err = args.to_options().unwrap_err().to_string();
        assert!(err.contains(&format!("--tls-ca file {}", bad.display())) && err.contains("no PEM `CERTIFICATE`"), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn parses_as_flags() {
        use clap::Parser;
        #[derive(Parser)]
        struct Cli {
            #[command(flatten)]
            conn: ConnectArgs,
        }
        let cli = Cli::try_parse_from(["x", "--tls-ca", "ca.pem", "--tls-server-name", "robot"]).unwrap();
        assert_eq!(cli.conn.tls_ca.as_deref(), Some(Path::new("ca.pem")));
        assert!(Cli::try_parse_from(["x", "--tls-cert", "c.pem"]).is_err(), "--tls-cert without --tls-key");
    }
}
