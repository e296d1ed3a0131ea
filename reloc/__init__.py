"""The Python client of the relocalisation service (`reloc.client`)."""
