"""The operator's view: the grate from above with rocks and break targets, as a PNG, as
JSON and as a live page served by the service (`[ui]`)."""
