"""qnav's deployable runtime: state builder, model loading, MAVLink loop. Never imports torch."""
