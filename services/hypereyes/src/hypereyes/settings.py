"""The settings base every service extends: configuration comes from environment variables."""

from typing import Annotated, Any, Self

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from hypereyes.service_token import check_tokens, outgoing


class ServiceSettings(BaseSettings):
    """Settings shared by every service. Field names are the environment variable names."""

    # Errors name the bad setting, never echo the environment (it holds secrets).
    model_config = SettingsConfigDict(
        case_sensitive=False, extra="ignore", frozen=True, hide_input_in_errors=True
    )

    HOST: str = Field("127.0.0.1", description="Interface the service listens on.")
    PORT: Annotated[int, Field(ge=1, le=65535)] = 8000
    LOG_LEVEL: str = Field("info", description="Log level: debug, info, warning, error.")
    REDIS_URL: str = Field("redis://127.0.0.1:6379/0", description="Redis connection URL.")
    REDIS_CLUSTER: bool = Field(
        False, description="REDIS_URL names a node of a Redis Cluster: use the cluster client."
    )
    REDIS_MAX_CONNECTIONS: Annotated[int, Field(ge=1)] = Field(
        64, description="Connections in this process's Redis pool (per node, on a cluster)."
    )
    REDIS_POOL_TIMEOUT_S: Annotated[float, Field(gt=0)] = Field(
        5.0, description="How long a caller waits for a free pooled connection."
    )
    REDIS_SOCKET_TIMEOUT_S: Annotated[float, Field(gt=0)] = Field(
        5.0, description="Timeout of one Redis command and of connecting."
    )
    HTTP_HEADER_TIMEOUT_S: Annotated[float, Field(gt=0)] = Field(
        10.0,
        description="Longest time for a request's head (request line and headers) to arrive "
        "whole, from the connection's opening or a next request's first byte; then a 408 and "
        "the connection is closed.",
    )
    HTTP_BODY_TIMEOUT_S: Annotated[float, Field(gt=0)] = Field(
        30.0,
        description="Longest silence between two pieces of a request's body (not the whole "
        "body's time); then a 408 where no response has begun, and the connection is closed.",
    )
    HTTP_MAX_CONNECTIONS: Annotated[int, Field(ge=1)] = Field(
        4096,
        description="Connections open at once on each of the process's listeners; one more "
        "is answered 503 and closed as it is accepted.",
    )
    OTEL_EXPORTER_OTLP_ENDPOINT: str | None = Field(
        None, description="OTLP/HTTP collector base URL; traces are exported only when set."
    )
    OTEL_SERVICE_NAME: str | None = Field(
        None, description="Service name on spans (default: the service's own name)."
    )

    HYPEREYES_SERVICE_TOKEN: SecretStr | None = Field(
        None,
        description="Bearer token between our services (internal APIs require it); during a "
        "rotation several, comma-separated: the first is sent, every one accepted.",
    )

    @field_validator("HYPEREYES_SERVICE_TOKEN")
    @classmethod
    def _check_tokens(cls, value: SecretStr | None) -> SecretStr | None:
        if value is None or not value.get_secret_value():  # empty: not set (as compose's)
            return None
        check_tokens(value.get_secret_value())
        return value

    @property
    def service_token(self) -> str | None:
        """The token this service sends to the others (the first configured)."""
        token = self.HYPEREYES_SERVICE_TOKEN
        return outgoing(token.get_secret_value()) if token else None

    @classmethod
    def from_env(cls, **overrides: Any) -> Self:
        """Read the environment, with explicit overrides (e.g. from command-line flags) on top."""
        return cls(**{k: v for k, v in overrides.items() if v is not None})
