"""The lamp's signal: OOK protocol, rolling-shutter row model, ID decoder and its design envelope,
steady tones (tone), VCD waveforms. Imports no other receiver subpackage."""
