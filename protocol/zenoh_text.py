"""Zenoh's error texts as users should read them: what happened, without the Rust source locations."""

from __future__ import annotations

import re

_RUST_WHERE = re.compile(r"\s+at\s+(?:/|[A-Za-z]:\\)\S*?\.rs:\d+\.?")


def zenoh_error(exc: BaseException | str) -> str:
    """A Zenoh error's text without the Rust source locations it carries ("... at /root/.cargo/.../tcp.rs:61.").

    >>> zenoh_error("Can not create a new TCP listener bound to tcp/127.0.0.1:7447: [127.0.0.1:7447: "
    ...             "Address already in use (os error 98) at /root/.cargo/git/x/tcp.rs:61.] at /root/y/unicast.rs:338.")
    'Can not create a new TCP listener bound to tcp/127.0.0.1:7447: [127.0.0.1:7447: Address already in use (os error 98)]'
    """
    return _RUST_WHERE.sub("", str(exc)).strip()
