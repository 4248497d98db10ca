"""CAN protocol (DBC), bus helpers, vcan and latency tools."""
