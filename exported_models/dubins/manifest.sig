{
  "format": "skeptic-bundle-signature/1",
  "algorithm": "ed25519",
  "digest": "3c911ca2d6e3772df093ee6fd51a66d578c90ea23670897b500cca053c406160",
  "key_id": "8ab435ed14df16e0",
  "signature": "wyHht1qps2bWs9bny/2lYxdqMqYqujvyDT+V5QFj+02JLeQdZ3kI9kWG1lk6JMyBrmFBZDXDijqDwhJ0vSeyDA=="
}
