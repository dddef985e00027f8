//! A job's callback: the final event POSTed to the request's `callback_url`, guarded against
//! server-side request forgery (an allow-list of hosts, every resolved address checked, no
//! redirects followed).

use crate::formats::json::FieldError;

use crate::wire::JobEvent;

/// A callback URL as a request may give it: http(s), to a host on the allow-list.
pub(super) fn check_url(url: &str, allow: &[String]) -> Result<(), FieldError> {
    let pointer = "/callback_url";
    let parsed = reqwest::Url::parse(url).map_err(|e| FieldError::new(pointer, format!("not a URL: {e}")))?;
    if !matches!(parsed.scheme(), "http" | "https") {
        return Err(FieldError::new(pointer, "only http and https callbacks"));
    }
    let host = parsed.host_str().unwrap_or_default();
    if !allow.iter().any(|h| h.eq_ignore_ascii_case(host)) {
        return Err(FieldError::new(pointer, format!("host {host:?} is not on the server's callback allow-list")));
    }
    Ok(())
}

/// POST the final event, retrying with exponential backoff (0.5 s, 1 s, 2 s, 4 s).
///
/// The host was on the allow-list when the job was accepted; here it is resolved once per
/// attempt, every address is checked ([`address_allowed`]) and the request goes to
/// the checked address only (no second lookup to rebind), and redirects are not followed: a
/// 3xx from an allowed host must not send the job's event anywhere else.
pub(super) async fn deliver(allow: &CallbackPolicy, url: &str, body: &JobEvent) {
    let mut delay = std::time::Duration::from_millis(500);
    for attempt in 1..=5 {
        match callback_client(allow, url).await {
            Err(reason) => {
                tracing::warn!(%url, reason, "job callback not sent");
                return;
            }
            Ok(http) => match http.post(url).json(body).send().await {
                Ok(res) if res.status().is_success() => return,
                Ok(res) if res.status().is_redirection() => {
                    tracing::warn!(%url, status = %res.status(), "job callback redirected; redirects are not followed");
                    return;
                }
                Ok(res) => tracing::warn!(%url, attempt, status = %res.status(), "job callback refused"),
                Err(e) => tracing::warn!(%url, attempt, error = %e, "job callback failed"),
            },
        }
        if attempt < 5 {
            tokio::time::sleep(delay).await;
            delay *= 2;
        }
    }
}

/// Which callback addresses may be reached.
#[derive(Debug, Clone, Default)]
pub struct CallbackPolicy {
    /// The allow-listed hosts (names or IP literals).
    pub allow_hosts: Vec<String>,
    /// Whether names may resolve to private, loopback or link-local addresses.
    pub allow_private: bool,
}

/// A client bound to the callback host's checked addresses, with redirects off.
async fn callback_client(policy: &CallbackPolicy, url: &str) -> Result<reqwest::Client, String> {
    let parsed = reqwest::Url::parse(url).map_err(|e| format!("not a URL: {e}"))?;
    let host = parsed.host_str().ok_or("no host")?.to_owned();
    if !policy.allow_hosts.iter().any(|h| h.eq_ignore_ascii_case(&host)) {
        return Err(format!("host {host:?} is not on the allow-list"));
    }
    let port = parsed.port_or_known_default().ok_or("no port")?;
    let builder = reqwest::Client::builder()
        .timeout(std::time::Duration::from_secs(5))
        .redirect(reqwest::redirect::Policy::none())
        .no_proxy();
    // An IP literal is connected to as written: allow-listing it is the explicit consent.
    if host.trim_start_matches('[').trim_end_matches(']').parse::<std::net::IpAddr>().is_ok() {
        return builder.build().map_err(|e| e.to_string());
    }
    let addrs: Vec<std::net::SocketAddr> = tokio::net::lookup_host((host.as_str(), port))
        .await
        .map_err(|e| format!("cannot resolve {host}: {e}"))?
        .collect();
    if addrs.is_empty() {
        return Err(format!("{host} has no address"));
    }
    if let Some(bad) = addrs.iter().find(|a| !address_allowed(a.ip(), policy.allow_private)) {
        return Err(format!(
            "{host} resolves to {}, a private, loopback or link-local address \
             (allow with --callback-allow-private-addresses)",
            bad.ip()
        ));
    }
    builder.resolve_to_addrs(&host, &addrs).build().map_err(|e| e.to_string())
}

/// Is `ip` a public address (or are private ones allowed)? Loopback, private (RFC 1918, ULA),
/// link-local, unspecified, CGNAT, broadcast and multicast addresses are not public.
pub fn address_allowed(ip: std::net::IpAddr, allow_private: bool) -> bool {
    use std::net::IpAddr;
    if allow_private {
        return !ip.is_unspecified() && !ip.is_multicast();
    }
    match ip {
        IpAddr::V4(v4) => {
            let o = v4.octets();
            !(v4.is_loopback()
                || v4.is_private()
                || v4.is_link_local()
                || v4.is_unspecified()
                || v4.is_broadcast()
                || v4.is_multicast()
                || v4.is_documentation()
                || o[0] == 0
                || (o[0] == 100 && (o[1] & 0xc0) == 64))
        }
        IpAddr::V6(v6) => {
            if let Some(v4) = v6.to_ipv4_mapped() {
                return address_allowed(IpAddr::V4(v4), false);
            }
            let first = v6.segments()[0];
            !(v6.is_loopback()
                || v6.is_unspecified()
                || v6.is_multicast()
                || (first & 0xfe00) == 0xfc00
                || (first & 0xffc0) == 0xfe80)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::address_allowed as ok;

    #[test]
    fn only_public_addresses_unless_private_is_allowed() {
        for private in [
            "127.0.0.1",
            "10.1.2.3",
            "172.16.0.1",
            "192.168.1.1",
            "169.254.169.254",
            "0.0.0.0",
            "100.64.0.1",
            "::1",
            "fe80::1",
            "fd00::1",
            "::ffff:127.0.0.1",
        ] {
            assert!(!ok(private.parse().unwrap(), false), "{private}");
        }
        for public in ["93.184.216.34", "2606:4700::1111"] {
            assert!(ok(public.parse().unwrap(), false), "{public}");
        }
        assert!(ok("127.0.0.1".parse().unwrap(), true));
    }
}
