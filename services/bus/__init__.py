"""The bus: the only package that imports zenoh. Settings -> session -> a service's Node."""
