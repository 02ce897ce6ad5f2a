"""The artifacts' formats, one module per artifact: the only code that writes and reads each file a
stage leaves for another (sleap-io's split of data model and formats)."""
