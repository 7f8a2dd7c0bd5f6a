"""The SSRF-safe image fetcher against real local HTTP(S) servers, with DNS answers injected."""

import ipaddress
import re
import socket
import ssl
import subprocess
import threading
import time
from collections.abc import AsyncIterator, Callable, Iterator
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

import pytest

from hypereyes_gateway.fetch import FetchError, ImageFetcher, Resolver, non_public_reason
from hypereyes_harness.supervisor import free_port

IMAGE = b"\x89PNG\r\n\x1a\n" + bytes(range(256)) * 4
MAX_BYTES = 100_000
CHUNK = b"\0" * 65_536


class _Server(ThreadingHTTPServer):
    other_port = 0  # where /to-loopback redirects
    release: threading.Event  # lets /slow answer
    paths: list[str]  # requests seen, for "was never contacted"
    sni_names: list[str | None]

    def handle_error(self, request: Any, client_address: Any) -> None:
        pass  # a client that hangs up early (size cap, timeout) is expected here


class _Handler(BaseHTTPRequestHandler):
    server: _Server

    def log_message(self, format: str, *args: Any) -> None:
        pass

    def do_GET(self) -> None:
        self.server.paths.append(self.path)
        route = self.path.split("?")[0]
        if route == "/image":
            self._send(200, IMAGE)
        elif route == "/host":  # what the fetcher sent as Host
            self._send(200, self.headers["Host"].encode())
        elif route == "/redirect":
            self._redirect("/image")
        elif m := re.fullmatch(r"/chain/(\d+)", route):
            n = int(m[1])
            self._redirect(f"/chain/{n - 1}") if n else self._send(200, IMAGE)
        elif route == "/loop":
            self._redirect("/loop")
        elif route == "/to-loopback":
            self._redirect(f"http://127.0.0.1:{self.server.other_port}/image")
        elif route == "/to-bad-punycode":
            self._redirect("http://xn--/x.jpg")
        elif route == "/to-bad-punycode-no-scheme":  # resolved against this URL by us alone
            self._redirect("//xn--/x.jpg")
        elif route == "/endless":
            self._endless()
        elif route == "/declared-huge":
            self.send_response(200)
            self.send_header("Content-Length", str(10**9))
            self.end_headers()
            self.wfile.write(CHUNK)
        elif route == "/slow":
            self.server.release.wait(timeout=10)
            self._send(200, IMAGE)
        else:
            self._send(404, b"not found")

    def _send(self, status: int, body: bytes) -> None:
        self.send_response(status)
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def _redirect(self, location: str) -> None:
        self.send_response(302)
        self.send_header("Location", location)
        self.send_header("Content-Length", "0")
        self.end_headers()

    def _endless(self) -> None:
        # HTTP/1.0 with no Content-Length: the body runs until the connection closes.
        self.send_response(200)
        self.end_headers()
        for _ in range(2_000):  # 128 MiB, in case the client never hangs up
            self.wfile.write(CHUNK)


def _serve(tls: ssl.SSLContext | None = None) -> Iterator[_Server]:
    server = _Server(("127.0.0.1", 0), _Handler)
    server.release, server.paths, server.sni_names = threading.Event(), [], []
    if tls is not None:
        tls.sni_callback = lambda _sock, name, _ctx: server.sni_names.append(name)
        server.socket = tls.wrap_socket(server.socket, server_side=True)
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.05})
    thread.start()
    try:
        yield server
    finally:
        server.release.set()
        server.shutdown()
        server.server_close()
        thread.join()


@pytest.fixture(scope="module")
def other() -> Iterator[_Server]:
    """A second local server, the target of the redirect to 127.0.0.1."""
    yield from _serve()


@pytest.fixture(scope="module")
def main_server(other: _Server) -> Iterator[_Server]:
    for server in _serve():
        server.other_port = other.server_address[1]
        yield server


@pytest.fixture
def server(main_server: _Server, other: _Server) -> Iterator[_Server]:
    main_server.release.clear()
    main_server.paths.clear()
    other.paths.clear()
    yield main_server
    main_server.release.set()  # let a /slow handler finish


@pytest.fixture(scope="module")
def cert(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A self-signed certificate (and key, same directory) for the name img.test."""
    folder = tmp_path_factory.mktemp("tls")
    command = "openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes"
    args = "-days 1 -subj /CN=img.test -addext subjectAltName=DNS:img.test"
    try:
        subprocess.run(
            [*command.split(), *args.split(), "-keyout", "key.pem", "-out", "cert.pem"],
            cwd=folder,
            check=True,
            capture_output=True,
        )
    except (OSError, subprocess.CalledProcessError) as exc:
        pytest.fail(
            f"openssl is needed to make a test certificate (apt-get install openssl): {exc}"
        )
    return folder / "cert.pem"


@pytest.fixture(scope="module")
def tls_server(cert: Path) -> Iterator[_Server]:
    context = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    context.load_cert_chain(cert, cert.parent / "key.pem")
    yield from _serve(context)


@dataclass
class FakeDNS:
    """Resolver answering from a table, counting lookups; unknown names don't exist."""

    answers: dict[str, list[str]] = field(default_factory=dict)
    lookups: list[str] = field(default_factory=list)

    async def __call__(self, host: str, port: int) -> list[str]:
        self.lookups.append(host)
        if host not in self.answers:
            raise socket.gaierror(socket.EAI_NONAME, "Name or service not known")
        return self.answers[host]


MakeFetcher = Callable[..., ImageFetcher]


@pytest.fixture
async def make_fetcher() -> AsyncIterator[MakeFetcher]:
    made: list[ImageFetcher] = []

    def make(
        *, allow: tuple[str, ...] = (), resolver: Resolver | None = None, **kw: Any
    ) -> ImageFetcher:
        settings: dict[str, Any] = {"max_bytes": MAX_BYTES, "timeout_s": 5.0, **kw}
        made.append(ImageFetcher(allow=allow, resolver=resolver or FakeDNS(), **settings))
        return made[-1]

    yield make
    for fetcher in made:
        await fetcher.aclose()


def url(server: _Server, path: str, host: str = "127.0.0.1", scheme: str = "http") -> str:
    return f"{scheme}://{host}:{server.server_address[1]}{path}"


async def refused(fetcher: ImageFetcher, target: str) -> str:
    with pytest.raises(FetchError) as info:
        await fetcher.fetch(target)
    message = str(info.value)
    assert "Traceback" not in message and "httpx" not in message
    return message


LOCAL = ("127.0.0.1/32",)


async def test_an_image_on_an_allowed_network_is_fetched(
    server: _Server, make_fetcher: MakeFetcher
) -> None:
    assert await make_fetcher(allow=LOCAL).fetch(url(server, "/image?token=x")) == IMAGE


async def test_the_same_url_without_allow_is_refused_as_loopback(
    server: _Server, make_fetcher: MakeFetcher
) -> None:
    message = await refused(make_fetcher(), url(server, "/image"))
    assert "127.0.0.1: loopback address" in message
    assert "publicly reachable" in message
    assert server.paths == []


@pytest.mark.parametrize(
    ("host", "why"),
    [
        ("169.254.169.254", "cloud metadata"),
        ("10.0.0.1", "private"),
        ("192.168.1.1", "private"),
        ("100.64.0.1", "CGNAT"),
        ("0.0.0.0", "unspecified"),
        ("224.0.0.1", "multicast"),
        ("[::1]", "loopback"),
        ("[::ffff:127.0.0.1]", "loopback"),
        ("[::ffff:169.254.169.254]", "cloud metadata"),
        ("[::127.0.0.1]", "loopback"),  # IPv4-compatible
        ("[2002:7f00:1::]", "loopback"),  # 6to4 of 127.0.0.1, "global" to ipaddress
        ("[fd00:ec2::254]", "cloud metadata"),
        ("[fe80::1]", "link-local"),
        ("[fc00::1]", "private"),
        ("[fec0::1]", "site-local"),
    ],
)
async def test_non_public_ip_literals_are_refused_without_dns(
    host: str, why: str, make_fetcher: MakeFetcher
) -> None:
    dns = FakeDNS()
    message = await refused(make_fetcher(resolver=dns), f"http://{host}/latest/meta-data/")
    assert f"{why} address" in message
    assert "publicly reachable" in message
    assert dns.lookups == []


@pytest.mark.parametrize(
    "answer", [["169.254.169.254"], ["93.184.215.14", "10.1.2.3"], ["2606:4700::1111", "::1"]]
)
async def test_a_public_name_resolving_to_any_internal_address_is_refused(
    answer: list[str], make_fetcher: MakeFetcher
) -> None:
    dns = FakeDNS({"images.example.com": answer})
    message = await refused(make_fetcher(resolver=dns), "https://images.example.com/cat.png")
    assert "the host 'images.example.com', which does not resolve to a public" in message
    assert "publicly reachable" in message
    # The internal address itself is not told to the user.
    assert not any(address in message for address in answer)


def test_public_addresses_pass_the_check() -> None:
    for address in ["93.184.215.14", "2606:4700::1111", "::ffff:8.8.8.8", "2002:808:808::"]:
        assert non_public_reason(ipaddress.ip_address(address)) is None, address


async def test_an_allowed_hostname_is_resolved_once_and_pinned(
    server: _Server, make_fetcher: MakeFetcher
) -> None:
    dns = FakeDNS({"img.test": ["127.0.0.1"]})
    fetcher = make_fetcher(allow=("img.test",), resolver=dns)
    # httpx can't resolve img.test itself, so this only works on the pinned address.
    body = await fetcher.fetch(url(server, "/host", host="IMG.test."))
    assert body == f"img.test.:{server.server_address[1]}".encode()
    assert dns.lookups == ["img.test"]


async def test_redirects_are_followed_up_to_the_limit(
    server: _Server, make_fetcher: MakeFetcher
) -> None:
    fetcher = make_fetcher(allow=LOCAL, max_redirects=3)
    assert await fetcher.fetch(url(server, "/redirect")) == IMAGE
    assert await fetcher.fetch(url(server, "/chain/3")) == IMAGE
    message = await refused(fetcher, url(server, "/chain/4"))
    assert "redirects more than 3 times" in message
    assert "final address of the image" in message


async def test_a_redirect_loop_is_cut_off(server: _Server, make_fetcher: MakeFetcher) -> None:
    message = await refused(make_fetcher(allow=LOCAL, max_redirects=2), url(server, "/loop"))
    assert "redirects more than 2 times" in message
    assert server.paths == ["/loop"] * 3


async def test_a_redirect_to_loopback_is_refused_after_an_allowed_hostname(
    server: _Server, other: _Server, make_fetcher: MakeFetcher
) -> None:
    dns = FakeDNS({"img.test": ["127.0.0.1"]})
    fetcher = make_fetcher(allow=("img.test",), resolver=dns)
    message = await refused(fetcher, url(server, "/to-loopback", host="img.test"))
    assert "redirects to a host that is not on the public internet" in message
    assert "127.0.0.1: loopback address" in message
    assert server.paths == ["/to-loopback"]
    assert other.paths == []


@pytest.mark.parametrize("path", ["/to-bad-punycode", "/to-bad-punycode-no-scheme"])
async def test_a_redirect_to_a_malformed_punycode_host_is_refused(
    path: str, server: _Server, make_fetcher: MakeFetcher
) -> None:
    dns = FakeDNS()
    message = await refused(make_fetcher(allow=LOCAL, resolver=dns), url(server, path))
    assert "redirects to an address that can't be used" in message
    assert "is not a valid domain name" in message
    assert server.paths == [path]
    assert dns.lookups == []


@pytest.mark.parametrize(
    ("target", "expected"),
    [
        ("file:///etc/passwd", "only http:// and https:// image URLs are supported, not file:"),
        ("ftp://example.com/cat.png", "only http:// and https:// image URLs are supported"),
        ("gopher://127.0.0.1:6379/_FLUSHALL", "not gopher:"),
        ("http://user:pass@127.0.0.1/image", "must not contain a username or password"),
        ("http://admin@127.0.0.1/image", "must not contain a username or password"),
        ("http:///image", "has no host"),
        ("http://xn--/x.jpg", "host 'xn--' is not a valid domain name"),
        ("https://xn--a.example/x.jpg", "host 'xn--a.example' is not a valid domain name"),
        ("http://XN--/x.jpg", "host 'xn--' is not a valid domain name"),
        ("http://example.com:99999/", "invalid port (99999); use 1 to 65535"),
        ("http://example.com:0/", "invalid port (0)"),
        ("http://example.com:http/", "not a valid URL (is the port a number?)"),
        ("https://example.com/" + "a" * 2048, "too long (2068 characters; the limit is 2048)"),
    ],
)
async def test_unusable_urls_are_refused_with_the_reason(
    target: str, expected: str, make_fetcher: MakeFetcher
) -> None:
    message = await refused(make_fetcher(allow=LOCAL), target)
    assert expected in message


async def test_a_declared_size_over_the_cap_is_refused_before_reading(
    server: _Server, make_fetcher: MakeFetcher
) -> None:
    message = await refused(make_fetcher(allow=LOCAL), url(server, "/declared-huge"))
    assert f"too large (1000000000 bytes; the limit is {MAX_BYTES} bytes)" in message
    assert "use a smaller image" in message


async def test_a_body_without_length_is_cut_off_at_the_cap(
    server: _Server, make_fetcher: MakeFetcher
) -> None:
    started = time.monotonic()
    message = await refused(make_fetcher(allow=LOCAL), url(server, "/endless"))
    assert f"too large (larger than that; the limit is {MAX_BYTES} bytes)" in message
    assert time.monotonic() - started < 2


async def test_a_slow_server_runs_into_the_time_cap(
    server: _Server, make_fetcher: MakeFetcher
) -> None:
    started = time.monotonic()
    message = await refused(make_fetcher(allow=LOCAL, timeout_s=0.3), url(server, "/slow"))
    assert "did not finish downloading within 0.3 s" in message
    assert "try again later" in message
    assert time.monotonic() - started < 2


async def test_a_404_names_the_status(server: _Server, make_fetcher: MakeFetcher) -> None:
    message = await refused(make_fetcher(allow=LOCAL), url(server, "/missing.png"))
    assert "returned HTTP 404 Not Found" in message
    assert "check that the URL is right" in message


async def test_connection_and_dns_failures_say_so(make_fetcher: MakeFetcher) -> None:
    fetcher = make_fetcher(allow=LOCAL)
    message = await refused(fetcher, f"http://127.0.0.1:{free_port()}/image")
    assert "could not be fetched: could not connect to '127.0.0.1'" in message
    message = await refused(fetcher, "https://no-such-host.example/cat.png")
    assert "the host 'no-such-host.example', which does not resolve to a public" in message


async def test_an_internal_name_and_a_missing_one_get_the_same_answer(
    make_fetcher: MakeFetcher,
) -> None:
    # Else anyone could probe which internal names exist through the error message.
    dns = FakeDNS({"db.internal": ["10.0.0.5"], "cache.internal": ["fd00::5"]})
    fetcher = make_fetcher(resolver=dns)
    answers = {
        name: (await refused(fetcher, f"https://{name}/x.png")).replace(name, "NAME")
        for name in ("db.internal", "cache.internal", "missing.internal")
    }
    assert len(set(answers.values())) == 1, answers


async def test_https_is_pinned_with_the_hostname_as_sni_and_certificate_name(
    tls_server: _Server, cert: Path, make_fetcher: MakeFetcher, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("SSL_CERT_FILE", str(cert))  # trust the test certificate
    dns = FakeDNS({"img.test": ["127.0.0.1"], "other.test": ["127.0.0.1"]})
    fetcher = make_fetcher(allow=("img.test", "other.test"), resolver=dns)
    body = await fetcher.fetch(url(tls_server, "/host", host="img.test", scheme="https"))
    assert body == f"img.test:{tls_server.server_address[1]}".encode()
    assert tls_server.sni_names == ["img.test"]
    # Same address, other name: the certificate is checked against the name, not the IP.
    message = await refused(fetcher, url(tls_server, "/image", host="other.test", scheme="https"))
    assert "TLS certificate is not valid for 'other.test'" in message


async def test_an_untrusted_certificate_is_refused(
    tls_server: _Server, make_fetcher: MakeFetcher, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("SSL_CERT_FILE", raising=False)
    monkeypatch.delenv("SSL_CERT_DIR", raising=False)
    fetcher = make_fetcher(allow=("img.test",), resolver=FakeDNS({"img.test": ["127.0.0.1"]}))
    message = await refused(fetcher, url(tls_server, "/image", host="img.test", scheme="https"))
    assert "could not be fetched: the server's TLS certificate is not valid" in message


async def test_the_system_resolver_is_used_by_default(server: _Server) -> None:
    fetcher = ImageFetcher(max_bytes=MAX_BYTES, timeout_s=5)
    try:
        message = await refused(fetcher, url(server, "/image", host="localhost"))
        assert "the host 'localhost', which does not resolve to a public address" in message
        assert server.paths == []
    finally:
        await fetcher.aclose()
