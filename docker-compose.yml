# errxfer's deployment: a zenoh router and the streaming services. Their definitions arrive with
# the streaming and deployment work; until then there is nothing to run here.
services: {}
