"""Store configuration from the environment (``SEGXFER_*`` variables)."""

from __future__ import annotations

from pathlib import Path

from pydantic import model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict


class StoreSettings(BaseSettings):
    """Where the database lives.

    ``SEGXFER_DATABASE_URL`` wins when set; otherwise a SQLite file
    ``<SEGXFER_DATA_DIR>/segxfer.db`` (data dir default ``./segxfer-data``).
    """

    model_config = SettingsConfigDict(env_prefix="SEGXFER_", extra="ignore")

    data_dir: Path = Path("./segxfer-data")
    database_url: str = ""

    @model_validator(mode="after")
    def _default_url(self) -> StoreSettings:
        if not self.database_url:
            self.database_url = f"sqlite:///{self.data_dir / 'segxfer.db'}"
        return self
