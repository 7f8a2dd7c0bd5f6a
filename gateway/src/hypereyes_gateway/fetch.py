"""Fetching user-supplied image URLs without letting users reach our internal network (SSRF).

A request may name an image by URL, which the gateway downloads. Left alone, that would let
anyone make the gateway fetch `http://169.254.169.254/` (cloud credentials), `localhost`
admin ports or hosts on the private network. The rules, checked on every hop:

* Only `http`/`https`, no `user:pass@`, a host (a malformed punycode `xn--` label is refused),
  a port in 1..65535, at most 2048 characters.
* The host is resolved once, and every address it resolves to must be public: not loopback,
  private, link-local (the metadata address included), unspecified, multicast, reserved,
  CGNAT, nor an IPv6 form that embeds such an IPv4 address. IP literals are checked the same.
* Operators may exempt internal image hosts with `allow`: CIDR networks or exact hostnames.
* The connection goes to the address that was checked (httpx never resolves the name again,
  so a DNS answer can't change between check and connect); the `Host` header and the TLS
  SNI/certificate name stay the original hostname.
* Redirects are followed by hand, at most `max_redirects`, each target checked from scratch.
* The body is streamed and capped at `max_bytes`, whatever Content-Length says, and the whole
  fetch (every hop and the body) must finish within `timeout_s`.

Every refusal is a `FetchError` whose message tells the user what was wrong with their URL.
"""

import asyncio
import contextlib
import ipaddress
import logging
import socket
import ssl
from collections.abc import Awaitable, Callable, Iterator, Sequence
from http.cookiejar import CookieJar, DefaultCookiePolicy

import httpx

__all__ = ["FetchError", "ImageFetcher", "Resolver"]

logger = logging.getLogger(__name__)

Resolver = Callable[[str, int], Awaitable[list[str]]]
IPAddress = ipaddress.IPv4Address | ipaddress.IPv6Address
IPNetwork = ipaddress.IPv4Network | ipaddress.IPv6Network

MAX_URL_CHARS = 2048
_DEFAULT_PORTS = {"http": 80, "https": 443}
_REDIRECTS = frozenset({301, 302, 303, 307, 308})
_METADATA = {ipaddress.ip_address("169.254.169.254"), ipaddress.ip_address("fd00:ec2::254")}
_CGNAT = ipaddress.ip_network("100.64.0.0/10")
# IPv6 ranges whose low 32 bits are an IPv4 address the packet may end up at.
_V4_COMPATIBLE = ipaddress.ip_network("::/96")
_NAT64 = ipaddress.ip_network("64:ff9b::/96")
_HEADERS = {
    "Accept": "image/*",
    # No compression: the size cap then counts what is on the wire, and a small compressed
    # body can't expand into a huge one in memory.
    "Accept-Encoding": "identity",
    "User-Agent": "HyperEyes-ImageFetcher/0.1",
}


class FetchError(Exception):
    """A URL that can't be used; the message tells the user why and what to do (it is returned
    in a 400/422 response body). Never includes stack traces or internal details."""


def _unreachable(host: str, hop: int) -> FetchError:
    """One answer whether a name does not resolve or resolves to a non-public address:
    telling the two apart would let anyone probe which internal names exist."""
    where = "redirects to" if hop else "names"
    return FetchError(
        f"the image URL {where} the host {host!r}, which does not resolve to a public "
        "address; use a publicly reachable image URL"
    )


async def _system_resolver(host: str, port: int) -> list[str]:
    infos = await asyncio.get_running_loop().getaddrinfo(host, port, type=socket.SOCK_STREAM)
    return list(dict.fromkeys(str(info[4][0]) for info in infos))


class ImageFetcher:
    def __init__(
        self,
        *,
        max_bytes: int,
        timeout_s: float,
        max_redirects: int = 3,
        allow: Sequence[str] = (),
        resolver: Resolver | None = None,
    ) -> None:
        if max_bytes <= 0 or timeout_s <= 0 or max_redirects < 0:
            raise ValueError("max_bytes and timeout_s must be > 0, max_redirects >= 0")
        self._max_bytes = max_bytes
        self._timeout_s = timeout_s
        self._max_redirects = max_redirects
        self._allowed_nets, self._allowed_hosts = _parse_allow(allow)
        self._resolve = resolver or _system_resolver
        self._client = _make_client(timeout_s)

    async def aclose(self) -> None:
        await self._client.aclose()

    async def fetch(self, url: str) -> bytes:
        """The body of the image at `url`, or FetchError saying why it can't be used."""
        try:
            async with asyncio.timeout(self._timeout_s):
                return await self._fetch(url)
        except TimeoutError:
            raise FetchError(self._timeout_message()) from None

    async def _fetch(self, url: str) -> bytes:
        target = _parse_url(url)
        for hop in range(self._max_redirects + 1):
            result = await self._hop(target, hop)
            if isinstance(result, bytes):
                return result
            target = _redirect_target(target, result)
        raise FetchError(
            f"the image URL redirects more than {self._max_redirects} times; "
            "use the final address of the image instead"
        )

    async def _hop(self, url: httpx.URL, hop: int) -> bytes | str:
        """One request: the body, or the Location of a redirect."""
        with _http_errors(url, self._timeout_message()):
            response = await self._send(url, hop)
            try:
                location = _redirect_location(response)
                return location if location is not None else await self._read_body(response)
            finally:
                await response.aclose()

    async def _send(self, url: httpx.URL, hop: int) -> httpx.Response:
        address = await self._checked_address(url, hop)
        # Pin the checked address: httpx connects to the IP in the URL and resolves nothing.
        request = self._client.build_request(
            "GET",
            url.copy_with(host=str(address)),
            headers={"Host": url.netloc.decode("ascii")},
            extensions=_tls_name(url),
        )
        logger.debug("fetching image: host=%s hop=%d", url.host, hop)
        try:
            return await self._client.send(request, stream=True)
        except UnicodeError:
            # httpx works out a redirect's next request even with follow_redirects=False
            # (`response.next_request`), decoding the Location's host on the way: a malformed
            # punycode label (`xn--`) raises idna.IDNAError there, before _redirect_target
            # sees it. Our URL's own host was decoded in _check_url, so this is the target's.
            raise FetchError(_redirect_refusal(f"its host {_BAD_IDNA}")) from None

    async def _checked_address(self, url: httpx.URL, hop: int) -> IPAddress:
        host = _hostname(url)
        literal = _ip_or_none(host)
        addresses = [literal] if literal is not None else await self._lookup(url, host, hop)
        if host not in self._allowed_hosts:
            for address in addresses:
                self._check_address(address, host, is_literal=literal is not None, hop=hop)
        return addresses[0]

    async def _lookup(self, url: httpx.URL, host: str, hop: int) -> list[IPAddress]:
        try:
            answers = await self._resolve(host, url.port or _DEFAULT_PORTS[url.scheme])
        except (OSError, UnicodeError):  # no such name, or one the IDNA codec rejects
            answers = []
        addresses = [a for a in map(_ip_or_none, answers) if a is not None]
        if not addresses or len(addresses) != len(answers):
            raise _unreachable(host, hop)
        return addresses

    def _check_address(self, address: IPAddress, host: str, *, is_literal: bool, hop: int) -> None:
        if any(address in net for net in self._allowed_nets):
            return
        why = non_public_reason(address)
        if why is None:
            return
        if not is_literal:
            raise _unreachable(host, hop)
        where = "redirects to a host that" if hop else "points to a host that"
        raise FetchError(
            f"the image URL {where} is not on the public internet ({address}: {why} address); "
            "use a publicly reachable image URL"
        )

    async def _read_body(self, response: httpx.Response) -> bytes:
        if not response.is_success:
            raise FetchError(
                f"the image URL returned HTTP {response.status_code} "
                f"{response.reason_phrase}; check that the URL is right and publicly accessible"
            )
        declared = response.headers.get("Content-Length", "")
        if declared.isdigit() and int(declared) > self._max_bytes:
            raise FetchError(self._too_big_message(f"{int(declared)} bytes"))
        body = bytearray()
        # Count what actually arrives: Content-Length may be absent or lie.
        async for chunk in response.aiter_bytes():
            body += chunk
            if len(body) > self._max_bytes:
                raise FetchError(self._too_big_message("larger than that"))
        return bytes(body)

    def _too_big_message(self, size: str) -> str:
        return (
            f"the image is too large ({size}; the limit is {self._max_bytes} bytes); "
            "use a smaller image"
        )

    def _timeout_message(self) -> str:
        return (
            f"the image URL did not finish downloading within {self._timeout_s:g} s; "
            "try again later, or use a faster host or a smaller image"
        )


def non_public_reason(address: IPAddress) -> str | None:
    """Why `address` is not a public internet address ("loopback", ...), or None if it is."""
    if isinstance(address, ipaddress.IPv6Address):
        embedded = _embedded_ipv4(address)
        if embedded is not None and (why := non_public_reason(embedded)) is not None:
            return why
        if address.ipv4_mapped is not None:
            return None  # ::ffff:a.b.c.d is just a.b.c.d, checked above
        if address.is_site_local:  # deprecated fec0::/10, which is_global doesn't know
            return "site-local"
    checks = (
        (address in _METADATA, "cloud metadata"),
        (address.is_loopback, "loopback"),
        (address.is_unspecified, "unspecified"),
        (address.is_link_local, "link-local"),
        (address.is_multicast, "multicast"),
        (address in _CGNAT, "CGNAT"),
        (address.is_private, "private"),
        (address.is_reserved, "reserved"),
        (not address.is_global, "non-global"),
    )
    return next((why for bad, why in checks if bad), None)


def _embedded_ipv4(address: ipaddress.IPv6Address) -> ipaddress.IPv4Address | None:
    """The IPv4 address an IPv6 address leads to, if any (mapped, compatible, NAT64, 6to4):
    e.g. 2002:7f00:1:: is "global" to `ipaddress`, yet a 6to4 relay takes it to 127.0.0.1."""
    if address.ipv4_mapped is not None:
        return address.ipv4_mapped
    if int(address) > 1 and (address in _V4_COMPATIBLE or address in _NAT64):  # not :: or ::1
        return ipaddress.IPv4Address(int(address) & 0xFFFF_FFFF)
    return address.sixtofour


def _parse_allow(allow: Sequence[str]) -> tuple[list[IPNetwork], set[str]]:
    nets: list[IPNetwork] = []
    hosts: set[str] = set()
    for entry in allow:
        name = entry.strip().lower().rstrip(".")
        if not name:
            raise ValueError(f"empty entry in the image fetch allow list: {entry!r}")
        try:
            nets.append(ipaddress.ip_network(name, strict=False))
        except ValueError:
            hosts.add(name)
    return nets, hosts


def _make_client(timeout_s: float) -> httpx.AsyncClient:
    # An explicit transport, and trust_env=False, keep HTTP(S)_PROXY from the environment out:
    # a proxy would resolve the name itself. The transport still honours SSL_CERT_FILE.
    # No keep-alive, so a TLS connection made for one hostname is never reused for another
    # hostname pinned to the same IP; no cookies, so nothing carries over between users.
    transport = httpx.AsyncHTTPTransport(
        trust_env=True, limits=httpx.Limits(max_keepalive_connections=0)
    )
    return httpx.AsyncClient(
        transport=transport,
        trust_env=False,
        follow_redirects=False,
        timeout=httpx.Timeout(timeout_s),
        headers=_HEADERS,
        cookies=CookieJar(policy=DefaultCookiePolicy(allowed_domains=[])),
    )


def _parse_url(url: str) -> httpx.URL:
    if len(url) > MAX_URL_CHARS:  # before parsing, so that huge input costs nothing
        raise FetchError(_too_long_message(len(url)))
    try:
        parsed = httpx.URL(url)
    except httpx.InvalidURL:
        raise FetchError("the image URL is not a valid URL (is the port a number?)") from None
    _check_url(parsed)
    return parsed


def _check_url(url: httpx.URL) -> None:
    if len(str(url)) > MAX_URL_CHARS:
        raise FetchError(_too_long_message(len(str(url))))
    if url.scheme not in _DEFAULT_PORTS:
        scheme = f"{url.scheme}:" if url.scheme else "a URL without a scheme"
        raise FetchError(f"only http:// and https:// image URLs are supported, not {scheme}")
    if url.userinfo:
        raise FetchError(
            "image URLs must not contain a username or password (user:pass@); "
            "use a URL that needs no login"
        )
    if not url.raw_host:
        raise FetchError("the image URL has no host; give a full URL like https://host/image.png")
    try:
        url.host  # noqa: B018 - decodes an `xn--` (punycode) host, raising if it is malformed
    except UnicodeError:  # idna.IDNAError is one
        raise FetchError(f"the image URL's host {_hostname(url)!r} {_BAD_IDNA}") from None
    if url.port is not None and not 0 < url.port < 65536:
        raise FetchError(f"the image URL has an invalid port ({url.port}); use 1 to 65535")


def _too_long_message(chars: int) -> str:
    return (
        f"the image URL is too long ({chars} characters; the limit is {MAX_URL_CHARS}); "
        "use a shorter URL"
    )


def _redirect_location(response: httpx.Response) -> str | None:
    if response.status_code not in _REDIRECTS:
        return None
    location: str = response.headers.get("Location", "")
    if not location:
        raise FetchError(
            f"the image URL returned a redirect (HTTP {response.status_code}) without a "
            "target; use the final address of the image instead"
        )
    return location


_BAD_IDNA = "is not a valid domain name (a malformed internationalized `xn--` label)"


def _redirect_refusal(why: object) -> str:
    return f"the image URL redirects to an address that can't be used: {why}"


def _redirect_target(current: httpx.URL, location: str) -> httpx.URL:
    try:
        # Relative to the URL as the user wrote it, not to the pinned IP we connected to.
        target = current.join(location)
    except httpx.InvalidURL:
        raise FetchError(_redirect_refusal("it is not a valid URL")) from None
    try:
        _check_url(target)
    except FetchError as exc:
        raise FetchError(_redirect_refusal(exc)) from None
    return target


def _hostname(url: httpx.URL) -> str:
    # raw_host is the ASCII (IDNA) form; lower-cased without the root dot so that the allow
    # list and DNS see one spelling.
    return url.raw_host.decode("ascii").lower().rstrip(".")


def _ip_or_none(text: str) -> IPAddress | None:
    try:
        address = ipaddress.ip_address(text)
    except ValueError:
        return None
    if isinstance(address, ipaddress.IPv6Address) and address.ipv4_mapped is not None:
        return address.ipv4_mapped  # connect (and match the allow list) over plain IPv4
    return address


def _tls_name(url: httpx.URL) -> dict[str, str]:
    """The name TLS must send (SNI) and check the certificate against: the URL's hostname,
    although the connection goes to an IP. (For an IP literal, the IP itself, as usual.)"""
    host = _hostname(url)
    if url.scheme != "https" or _ip_or_none(host) is not None:
        return {}
    return {"sni_hostname": host}


@contextlib.contextmanager
def _http_errors(url: httpx.URL, timeout_message: str) -> Iterator[None]:
    """httpx errors as FetchErrors a user can act on, without internals."""
    try:
        yield
    except httpx.TimeoutException:
        raise FetchError(timeout_message) from None
    except httpx.ConnectError as exc:
        if _is_certificate_error(exc):
            why = f"the server's TLS certificate is not valid for {_hostname(url)!r}"
        else:
            why = f"could not connect to {_hostname(url)!r}"
        raise FetchError(f"the image URL could not be fetched: {why}") from exc
    except (httpx.HTTPError, httpx.InvalidURL) as exc:
        why = _HTTP_ERROR_REASONS.get(type(exc), "the download failed")
        raise FetchError(f"the image URL could not be fetched: {why}") from exc


_HTTP_ERROR_REASONS: dict[type[Exception], str] = {
    httpx.RemoteProtocolError: "the server sent an invalid HTTP response",
    httpx.ReadError: "the connection was interrupted",
    httpx.WriteError: "the connection was interrupted",
    httpx.DecodingError: "the server sent a body that could not be decoded",
}


def _is_certificate_error(exc: BaseException) -> bool:
    cause: BaseException | None = exc
    while cause is not None:
        if isinstance(cause, ssl.SSLCertVerificationError):
            return True
        cause = cause.__cause__ or cause.__context__
    return False
