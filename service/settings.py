"""The service's settings: the one ``Settings`` shared with the workers (see ``jobstore.settings``)."""

from jobstore.settings import DEFAULT_BROKER_URL, Settings, get_settings

__all__ = ["DEFAULT_BROKER_URL", "Settings", "get_settings"]
