"""The ``extract`` stage: frozen-encoder features of every annotated step's observations.

``config.py`` holds the options, ``stage.py`` the stage (parts, shards, resume, tables).
"""
