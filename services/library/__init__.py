"""The skill library shared by every cell: releases of accepted skills with provenance."""
