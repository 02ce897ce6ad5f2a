"""The science of dlpose: one module per stage; `stages.registry` lists them for the engine.

Importing one stage module imports only what it needs (the video stages do not load torch).
"""
