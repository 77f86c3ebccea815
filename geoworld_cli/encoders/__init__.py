"""Frozen video encoders behind one interface (``base.Encoder``); pick one by name with
``registry.get_encoder(name, **options)``: ``pixels``, ``efficientnet-lite0``, ``vjepa2``."""
