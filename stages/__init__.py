"""The science of dlpose: one module per stage; `STAGES` is the registry the engine reads."""
