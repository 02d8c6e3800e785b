{
  "format": "skeptic-bundle-signature/1",
  "algorithm": "ed25519",
  "digest": "ff23f9af9698a1bcac5eed81c683ed7abd9985656af324d7fc2616292c73c7b9",
  "key_id": "8ab435ed14df16e0",
  "signature": "0Ay99mwHydUxbVlYvV+MxzwHTiiH+l2+D+en0smfKpCCKaLg3VAbAdhD4GRlcplaRpqSmnDQZ75VKO7j2Y+yBQ=="
}
