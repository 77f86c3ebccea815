"""The ``extract`` stage: frozen-encoder features of every annotated step's observations.

``config.py`` holds the options, ``work.py`` the plan (dataset, split, parts, work id),
``parts.py`` the part files (resume, shards, merge, tables), ``pipe.py`` the threaded decode
pipe, ``stage.py`` the stage.
"""
