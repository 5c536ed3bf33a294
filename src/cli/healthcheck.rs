//! `lkalert healthcheck --url …`: exits 0 when the URL answers 200, 1 otherwise.
//!
//! The container image's `HEALTHCHECK` runs this, so the slim runtime image needs no curl. A
//! plain HTTP/1.1 GET over a std socket is all a probe of the local server needs; TLS and
//! redirects are deliberately out of scope.

use std::io::{Read, Write};
use std::net::{TcpStream, ToSocketAddrs};
use std::time::Duration;

use anyhow::{bail, Context, Result};

#[derive(Debug, clap::Args)]
pub struct HealthcheckArgs {
    /// `http://host:port/path` to GET.
    #[arg(
        long,
        env = "LKALERT_HEALTHCHECK_URL",
        default_value = "http://127.0.0.1:8080/healthz"
    )]
    pub url: String,
    /// Connect + answer timeout, ms.
    #[arg(long, default_value_t = 2000)]
    pub timeout_ms: u64,
}

pub fn run(args: HealthcheckArgs) -> Result<()> {
    let target = HttpUrl::parse(&args.url)?;
    let status = get_status(&target, Duration::from_millis(args.timeout_ms))
        .with_context(|| format!("probing {}", args.url))?;
    if status != 200 {
        bail!("{} answered HTTP {status}", args.url);
    }
    Ok(())
}

/// The parts of an `http://` URL a GET needs.
#[derive(Debug, PartialEq)]
struct HttpUrl {
    host: String,
    port: u16,
    path: String,
}

impl HttpUrl {
    fn parse(url: &str) -> Result<Self> {
        let rest = url
            .strip_prefix("http://")
            .with_context(|| format!("healthcheck URL `{url}` must start with http://"))?;
        let (authority, path) = match rest.find('/') {
            Some(i) => (&rest[..i], &rest[i..]),
            None => (rest, "/"),
        };
        let (host, port) = match authority.rsplit_once(':') {
            Some((h, p)) => {
                let port = p
                    .parse()
                    .with_context(|| format!("healthcheck URL `{url}`: bad port `{p}`"))?;
                (h, port)
            }
            None => (authority, 80),
        };
        if host.is_empty() {
            bail!("healthcheck URL `{url}` has no host");
        }
        Ok(HttpUrl {
            host: host.to_string(),
            port,
            path: path.to_string(),
        })
    }
}

fn get_status(url: &HttpUrl, timeout: Duration) -> Result<u16> {
    let addr = (url.host.as_str(), url.port)
        .to_socket_addrs()
        .context("resolving the host")?
        .next()
        .context("the host resolves to no address")?;
    let mut stream = TcpStream::connect_timeout(&addr, timeout).context("connecting")?;
    stream.set_read_timeout(Some(timeout))?;
    stream.set_write_timeout(Some(timeout))?;
    let request = format!(
        "GET {} HTTP/1.1\r\nHost: {}:{}\r\nConnection: close\r\nUser-Agent: lkalert-healthcheck\r\n\r\n",
        url.path, url.host, url.port
    );
    stream
        .write_all(request.as_bytes())
        .context("sending the request")?;
    // The status line is all we need; 256 bytes always hold it.
    let mut head = [0u8; 256];
    let mut filled = 0;
    while filled < head.len() && !head[..filled].contains(&b'\n') {
        let n = stream
            .read(&mut head[filled..])
            .context("reading the answer")?;
        if n == 0 {
            break;
        }
        filled += n;
    }
    parse_status_line(&head[..filled])
}

fn parse_status_line(head: &[u8]) -> Result<u16> {
    let text = String::from_utf8_lossy(head);
    let line = text.lines().next().unwrap_or_default();
    let mut parts = line.split_whitespace();
    match (parts.next(), parts.next()) {
        (Some(v), Some(code)) if v.starts_with("HTTP/") => code
            .parse()
            .with_context(|| format!("bad status code in `{line}`")),
        _ => bail!("not an HTTP answer: `{line}`"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn urls_split_into_host_port_and_path() {
        let u = HttpUrl::parse("http://127.0.0.1:8080/healthz").unwrap();
        assert_eq!(
            (u.host.as_str(), u.port, u.path.as_str()),
            ("127.0.0.1", 8080, "/healthz")
        );
        let u = HttpUrl::parse("http://lkalert").unwrap();
        assert_eq!((u.port, u.path.as_str()), (80, "/"));
        assert!(HttpUrl::parse("https://x/healthz").is_err());
        assert!(HttpUrl::parse("http://x:port/").is_err());
        assert!(HttpUrl::parse("http://:80/").is_err());
    }

    #[test]
    fn status_lines_give_their_code() {
        assert_eq!(
            parse_status_line(b"HTTP/1.1 503 Service Unavailable\r\n").unwrap(),
            503
        );
        assert!(parse_status_line(b"SSH-2.0-OpenSSH\r\n").is_err());
        assert!(parse_status_line(b"").is_err());
    }

    #[test]
    fn a_closed_port_is_an_error_naming_the_url() {
        // Bind then drop: the port is free and nothing listens on it.
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let url = format!("http://127.0.0.1:{port}/healthz");
        let err = run(HealthcheckArgs {
            url: url.clone(),
            timeout_ms: 500,
        })
        .unwrap_err();
        assert!(format!("{err:#}").contains(&url), "{err:#}");
    }
}
