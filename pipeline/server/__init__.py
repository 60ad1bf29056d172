"""The tile server and browser viewer of the difference maps (``furnace serve``)."""

from furnace_wall.pipeline.server.app import ServerConfig, create_app, serve

__all__ = ["ServerConfig", "create_app", "serve"]
