"""The running service: acquisition threads, frame sync, perception worker, supervisor."""
