"""The stack's tools, above every service: the `tt` command line, `tt up`, `tt bench`, the in-process
harness, recordings, reports, `tt topics` and `tt router`. Nothing below imports this package."""
