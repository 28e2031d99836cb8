"""Command modules that wire several layers together (above every library layer)."""
