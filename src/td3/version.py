"""td3's version, in one place: the package's face, export metadata and the build read it from here."""

__version__ = "0.1.0"
