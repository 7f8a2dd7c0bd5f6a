"""A command run inside a running container, as `docker exec` does."""

from docker.models.containers import Container


def run_in(container: Container, *argv: str) -> tuple[int, str]:
    """Its exit status and its output (stdout and stderr), decoded."""
    result = container.exec_run(list(argv))
    output = result.output
    # Neither a stream nor detached: exec_run was asked for neither.
    assert isinstance(output, bytes) and result.exit_code is not None
    return result.exit_code, output.decode(errors="replace").strip()
