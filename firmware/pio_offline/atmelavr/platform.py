"""The `atmelavr` platform class. PlatformIO looks it up by name (`AtmelavrPlatform`);
everything it needs is in platform.json and builder/."""
from platformio.public import PlatformBase


class AtmelavrPlatform(PlatformBase):
    pass
