"""`errxfer deploy-config`: a deployment file -> router config, credentials, env files."""
