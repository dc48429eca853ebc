/** embed.html: one full-window widget whose attributes come from the query string (iframe embedding). */
import './one-rig-reach';

const el = document.createElement('one-rig-reach');
for (const [k, v] of new URLSearchParams(location.search)) {
  if (k === 'autoplay') {
    if (v !== '0' && v !== 'false') el.setAttribute('autoplay', '');
  } else {
    el.setAttribute(k, v);
  }
}
document.body.append(el);
