"""Floors 1-3 of bac: config specs, field docs, user errors, the device-parallel helpers;
imported by every layer above, importing none of them."""
