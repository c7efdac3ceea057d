"""The lamp's signal: OOK protocol, rolling-shutter row model, ID decoder and its design envelope,
VCD waveforms. Imports no other receiver subpackage."""
